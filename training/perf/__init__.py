"""Performance and endurance tools: ``consensus-bench`` (:mod:`.bench`) and the soak run
(:mod:`.soak`)."""
