"""The model and its frames: the physics of a sighting (the one measurement model), the term table,
the ranges of inputs, the determined/weak/undetermined rule, priors."""
