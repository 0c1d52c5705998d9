"""Training, evaluation and benchmark entry points for consensus_env.

Imports run one way: :mod:`training.cli`, :mod:`training.files` and :mod:`training.args` at the
bottom; :mod:`training.evaluation` and :mod:`training.perf` on top of them; :mod:`training.train`
and :mod:`training.rllib_train` on top of evaluation. A test holds the graph acyclic.
"""
