"""rehyb_envs: gymnasium environments of rehyb-torch (installed from the ``envs/`` folder).

Importing this package registers every environment under the ``rehyb`` namespace (lazy string
entry points, so importing is cheap)::

    import gymnasium as gym
    import rehyb_envs  # noqa: F401  (registers the ids)

    env = gym.make("rehyb/Manipulandum-v0")

Ids: ``rehyb/Manipulandum-v0``, ``rehyb/TwoLinkArm-v0``, ``rehyb/ExoArm4-v0``, ``rehyb/FESElbow-v0``
(the last one when ``rehyb_envs/fes_elbow.py`` is present). See ``docs/envs.md``.
"""

from __future__ import annotations

import os

from gymnasium.envs.registration import register, registry

__all__ = ["ENV_IDS"]

_HERE = os.path.dirname(os.path.abspath(__file__))

_SPECS = [
    # id, entry point, max_episode_steps (None: the env truncates itself at the end of its reference)
    ("rehyb/Manipulandum-v0", "rehyb_envs.manipulandum:ManipulandumEnv", "manipulandum.py"),
    ("rehyb/TwoLinkArm-v0", "rehyb_envs.two_link_arm:TwoLinkArmEnv", "two_link_arm.py"),
    ("rehyb/ExoArm4-v0", "rehyb_envs.exo_arm:ExoArm4Env", "exo_arm.py"),
    ("rehyb/FESElbow-v0", "rehyb_envs.fes_elbow:FESElbowEnv", "fes_elbow.py"),
]

ENV_IDS: list[str] = []
"""The ids registered by this import (only those whose module file exists)."""

for _id, _entry, _file in _SPECS:
    if not os.path.exists(os.path.join(_HERE, _file)):
        continue
    if _id not in registry:
        register(id=_id, entry_point=_entry)
    ENV_IDS.append(_id)
