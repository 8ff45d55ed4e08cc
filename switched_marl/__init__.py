"""switched-marl: a benchmark suite for optimal control of state-dependent switched systems
with multi-agent reinforcement learning.

Environments (one simulator, three APIs)::

    import switched_marl
    system = switched_marl.load_system("FO-v0")      # the validated card
    aec = switched_marl.envs.aec_env("FO-v0")        # PettingZoo AEC, agents = regions
"""

import os

# TorchRL logs every replay-buffer allocation at INFO, on stderr, through its own handler,
# and reads its level from RL_LOGGING_LEVEL once, when torchrl is first imported: the
# default set here, before any module of this package imports torchrl, keeps a library's
# output quiet; a level the user set in the environment wins.
os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

from switched_marl.catalogue import env_ids, load_system

__version__ = "0.1.0"
__all__ = ["__version__", "env_ids", "load_system"]
