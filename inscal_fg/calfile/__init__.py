"""The calibration file: its format, the one strict reader, the writer."""
