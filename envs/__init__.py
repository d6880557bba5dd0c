"""rehyb_envs: gymnasium environments of rehyb-torch (installed from the ``envs/`` folder).

Importing this package registers every environment under the ``rehyb`` namespace (lazy string
entry points, so importing is cheap)::

    import gymnasium as gym
    import rehyb_envs  # noqa: F401  (registers the ids)

    env = gym.make("rehyb/Manipulandum-v0")

Ids: ``rehyb/Manipulandum-v0``, ``rehyb/TwoLinkArm-v0``, ``rehyb/ExoArm4-v0``, ``rehyb/FESElbow-v0``.
See ``docs/envs.md``.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

__all__ = ["ENV_IDS"]

_SPECS = [
    # id, lazy entry point (each env truncates itself at the end of its reference)
    ("rehyb/Manipulandum-v0", "rehyb_envs.manipulandum:ManipulandumEnv"),
    ("rehyb/TwoLinkArm-v0", "rehyb_envs.two_link_arm:TwoLinkArmEnv"),
    ("rehyb/ExoArm4-v0", "rehyb_envs.exo_arm:ExoArm4Env"),
    ("rehyb/FESElbow-v0", "rehyb_envs.fes_elbow:FESElbowEnv"),
]

ENV_IDS: list[str] = [env_id for env_id, _ in _SPECS]
"""Every id registered by this import."""

for _id, _entry in _SPECS:
    if _id not in registry:
        register(id=_id, entry_point=_entry)
