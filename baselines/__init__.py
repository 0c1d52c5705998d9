"""Classical controllers for consensus_env: the paper's adaptive controller first."""
