"""Package data: the native learners' hyperparameters, one JSON file per learner
(:func:`training.learners.native_config`), written by ``consensus-tune --algo NAME --write``."""
