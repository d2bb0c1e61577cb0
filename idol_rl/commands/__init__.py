"""The command layer of ``idol-rl``: one function per sub-command, above the library.

:mod:`idol_rl.cli` composes a command's hydra configuration (``configs/<name>.yaml``) and
calls its function here; each function checks its configuration
(:mod:`idol_rl.commands.schema`) before any work, calls the library (``idol_rl.data``,
``idol_rl.sim``, ``idol_rl.sensors``, ``idol_rl.trainers``, ``idol_rl.evaluation``, ...)
and prints what a user reads. As TorchRL keeps its scripts apart from the library, the
library never imports this package nor :mod:`idol_rl.cli` (tests/test_layers.py checks it).

- :mod:`~idol_rl.commands.data`: ``generate``, ``validate``, ``anchors``, ``cache``, ``features``
- :mod:`~idol_rl.commands.train`: ``pretrain``, ``finetune``
- :mod:`~idol_rl.commands.evaluate`: ``eval``
- :mod:`~idol_rl.commands.viz`: ``viz`` (pictures of a run)
- :mod:`~idol_rl.commands.sweep`, :mod:`~idol_rl.commands.ablate`: N seeds of the training
  commands, their statistics and tables
"""
