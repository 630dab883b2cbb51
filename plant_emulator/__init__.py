"""The plant: the inverted pendulum model, its sensor, plant faults, and the sample/advance sequence every runner shares."""
