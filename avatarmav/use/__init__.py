"""Use an avatar: evaluation, reenactment and novel views, expression fidelity."""
