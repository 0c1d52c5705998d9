"""Training, evaluation and benchmark entry points for consensus_env."""
