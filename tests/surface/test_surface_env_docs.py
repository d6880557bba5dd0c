"""Every registered environment documents itself gymnasium-style: its class docstring has the
sections Action space, Observation space, Rewards, Episode end and Arguments, and Arguments names
every constructor argument."""

from __future__ import annotations

import importlib
import inspect
import re

import pytest
from gymnasium.envs.registration import registry

import rehyb_envs

SECTIONS = ("Action space", "Observation space", "Rewards", "Episode end", "Arguments")


def _env_class(env_id: str) -> type:
    module, name = registry[env_id].entry_point.split(":")
    return getattr(importlib.import_module(module), name)


def sections(doc: str) -> dict[str, str]:
    """``{header: body}`` of a Google-style docstring (a header is a line ``Name:`` on its own)."""
    doc = inspect.cleandoc(doc)
    out: dict[str, str] = {}
    current = None
    for line in doc.splitlines():
        m = re.fullmatch(r"([A-Z][A-Za-z ]+):", line.strip())
        if m and not line.startswith(" "):
            current = m.group(1)
            out[current] = ""
        elif current is not None:
            out[current] += line + "\n"
    return out


def test_sections_parser_on_a_known_docstring():
    doc = """Title.

    Action space:
        a box.

    Arguments:
        x: the x.
        y, z: both.
    """
    s = sections(doc)
    assert list(s) == ["Action space", "Arguments"] and "y, z" in s["Arguments"]


@pytest.mark.parametrize("env_id", rehyb_envs.ENV_IDS)
def test_env_docstring_has_gymnasium_sections_and_names_every_argument(env_id):
    cls = _env_class(env_id)
    s = sections(cls.__doc__ or "")
    missing = [h for h in SECTIONS if not s.get(h, "").strip()]
    assert not missing, (cls.__name__, missing)
    params = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
    assert params, cls.__name__
    undocumented = [p for p in params if not re.search(rf"(?<![\w.]){re.escape(p)}\b", s["Arguments"])]
    assert not undocumented, (cls.__name__, undocumented)
