"""The korr saves the repository holds (run checkpoints under runs/, exports under policies/refined/) load
from any clone: each names its base by a path relative to the save that stays inside the repository and
finds the committed base there. A save written while its base lived in another checkout names a path
outside this one, which loads on that machine only."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def korr_saves() -> list[Path]:
    configs = [
        *REPO.glob("runs/**/pretrained_model/config.json"),
        *REPO.glob("policies/refined/*/config.json"),
    ]
    return sorted(c.parent for c in configs if json.loads(c.read_text()).get("type") == "korr")


@pytest.mark.parametrize("save", korr_saves(), ids=lambda p: str(p.relative_to(REPO)))
def test_each_save_names_its_base_inside_the_repository(save: Path) -> None:
    from lerobot_korr.policy.base import find_base

    config = json.loads((save / "config.json").read_text())
    reference = config["base_policy_path"]
    if config.get("embed_base") or not reference.startswith((".", "/")):
        return  # an embedded copy or a Hub repo id: nothing here to resolve
    assert not Path(reference).is_absolute(), f"{reference} is this machine's absolute path"
    # Lexically, not through symlinks: a link on this machine must not hide a path outside the clone.
    target = Path(os.path.normpath(save / reference))
    assert target.is_relative_to(REPO), f"{reference} leaves the repository: {target}"
    found = find_base(reference, relative_to=save)
    assert found.directory == target.resolve() and (found.directory / "config.json").is_file()
