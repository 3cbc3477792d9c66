"""The upper-level policy over movement-primitive parameters and episodic contextual REPS."""
