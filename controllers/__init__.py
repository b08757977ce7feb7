"""Time-optimal planning, backstepping tracking control and closed-loop validation."""
