"""The people-facing helpers of inscal_fg.errors: one-line messages naming what to fix."""

import pytest
from inscal_fg.errors import InputError, located, name_values


def test_located_leaves_out_unknown_parts():
    assert (
        located("s.csv", 3, "theo_el_deg", "95 is out", "fix it")
        == "s.csv:3:theo_el_deg: 95 is out; fix it"
    )
    assert located(None, None, "--knot-s", "bad", "fix") == "--knot-s: bad; fix"


def test_name_values_reads_signed_numbers_and_strips_names():
    assert name_values([" g = -3.5", "tx=2"], "--param", example="g=1") == {"g": -3.5, "tx": 2.0}


@pytest.mark.parametrize(
    "items, positive, says",
    [
        (["g"], False, "expected NAME=NUMBER"),
        (["=3"], False, "expected NAME=NUMBER"),
        (["g=x"], False, "expected NAME=NUMBER"),
        (["g=nan"], False, "expected NAME=NUMBER"),
        (["q=0"], True, "a positive number"),
        (["g=1", "g=2"], False, "g given twice"),
    ],
)
def test_name_values_refuses_with_one_line(items, positive, says):
    with pytest.raises(InputError) as err:
        name_values(items, "--opt", example="g=1", positive=positive)
    msg = str(err.value)
    assert msg.startswith("--opt") and says in msg and "\n" not in msg
