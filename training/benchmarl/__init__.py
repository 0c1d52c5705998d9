"""The BenchMARL trainer of the benchmark tasks (the ``benchmarl`` extra).

* ``python -m training.benchmarl --algorithm mappo --task Ring10-v1 --seed 0``
  (:mod:`training.benchmarl.run`): one experiment, IPPO, MAPPO, MASAC, MADDPG, IDDPG or ISAC, on the
  task family of :mod:`consensus_env.benchmarl`.
* ``--sb3-ppo`` (:mod:`training.benchmarl.sb3_ppo`): IPPO and MAPPO with SB3 PPO's advantage
  normalisation, orthogonal initialisation and state-independent log-std Gaussian.
* :mod:`training.benchmarl.export`: an experiment's actor into the safe policy format (what
  ``consensus-eval --policy benchmarl:PATH`` loads); :mod:`training.benchmarl.policy`: a live
  BenchMARL policy module as a controller.

Importing this package imports neither torch nor BenchMARL.
"""
