"""The safe, self-describing policy format: weights in ``.npz`` plus a JSON spec; loading runs no code.

A saved policy is a directory with exactly two files:

* ``policy.json``: the :class:`PolicySpec` (``"format": "consensus_env-policy/1"``): the network
  (:class:`NetworkSpec`), the observation it reads and its action mapping
  (:class:`ObservationSpec`: neighbour slots, ``prev_action``, ``time_feature``, ``scale_free``,
  ``action_gain``, frame stack), the task id and definition hash (or the scenario options) it was
  trained on, the interface, the normaliser, its origin and the library versions;
* ``weights.npz``: named float32/float64 arrays (:mod:`consensus_env.policies.network` lists the
  names and shapes), read with ``np.load(allow_pickle=False)``.

::

    from consensus_env.policies import load_policy
    policy = load_policy("models/paper-random-ppo/policy")      # validated; no torch, no pickle
    controller = policy.bind(env)                                # refuses another observation spec
    actions, state = controller.predict(obs)                     # (rows, 1) in [-1, 1]

:func:`save_policy` writes one atomically, :func:`load_policy` reads one, :class:`SavedPolicy`
holds one in memory (:meth:`SavedPolicy.forward`: the numpy forward pass, as torch computes it),
:meth:`SavedPolicy.bind` makes it a controller of an env (:class:`BoundPolicy`: the refusal rules,
re-padding to the policy's neighbour slots, frame stacking, recurrent state). The exporters from
SB3, BenchMARL and RLlib live in ``training.export`` (``consensus-export``).
"""

from consensus_env.policies.bound import BoundPolicy, check_binding, env_observation_spec
from consensus_env.policies.layout import frame_index, relayout, take_frame
from consensus_env.policies.saved import SavedPolicy, check_weights
from consensus_env.policies.spec import FORMAT, NetworkSpec, ObservationSpec, PolicySpec
from consensus_env.policies.store import (
    POLICY_FILE,
    PREFIXES,
    WEIGHTS_FILE,
    find_policy,
    library_versions,
    load_bound,
    load_policy,
    load_saved,
    read_spec,
    read_weights,
    resolve_policy,
    save_policy,
)

__all__ = [
    "FORMAT",
    "POLICY_FILE",
    "PREFIXES",
    "WEIGHTS_FILE",
    "BoundPolicy",
    "NetworkSpec",
    "ObservationSpec",
    "PolicySpec",
    "SavedPolicy",
    "check_binding",
    "check_weights",
    "env_observation_spec",
    "find_policy",
    "frame_index",
    "library_versions",
    "load_bound",
    "load_policy",
    "load_saved",
    "read_spec",
    "read_weights",
    "relayout",
    "resolve_policy",
    "save_policy",
    "take_frame",
]
