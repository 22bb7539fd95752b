"""The live tool estimator service (`intap tool-estimator`): mass, centre of mass and sensor bias from the wrench."""
