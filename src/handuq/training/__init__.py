"""Lightning training of :class:`handuq.models.HandPoseModel` (``docs/training.md``).

``load_config(path, overrides)`` -> :class:`~handuq.training.config.RunConfig`;
``train(config, out_dir, resume=False) -> Path`` (:mod:`handuq.training.run`) returns the
run's ``checkpoints/last.ckpt``.
"""
