"""Join dataset roots into one to train on: the expert's demonstrations and a DAgger round of them
(``collect --driver``), which keeps a root of its own because its provenance names the student that drove.

Each finished episode of each source is hard-linked into ``out/episodes`` (copied where the filesystem
cannot link), through a temporary folder renamed into place, as the writer does: a reader sees a whole
episode or none, and a killed merge re-run with the same sources finishes the rest. Episode ids must be
unique across the sources (collections with different ``--seed`` never share one). The merged manifest's
provenance lists every source root and its own provenance, so a training run's data says what it joins.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dtcp_bench.data.schema import EPISODES_DIR, MANIFEST_FILE, DatasetError
from dtcp_bench.data.writer import DatasetRoot, finished_episodes, read_manifest, temp_episode_dir


def merge_provenance(sources: Sequence[Path]) -> dict[str, Any]:
    """The merged root's provenance: each source's root (as an absolute path) and its manifest's."""
    rows = []
    for source in sources:
        path = source / MANIFEST_FILE
        if not path.is_file():
            raise DatasetError(f"{path}: missing; expected a dataset root to merge")
        stored = read_manifest(path)
        rows.append({"root": str(source.resolve()), "provenance": stored.get("provenance", {})})
    return {"kind": "merged", "sources": rows}


def _link_tree(src: Path, dst: Path) -> None:
    dst.mkdir()
    for item in sorted(src.iterdir()):
        target = dst / item.name
        if item.is_dir():
            _link_tree(item, target)
            continue
        try:
            os.link(item, target)
        except OSError:  # another filesystem, or one without hard links
            shutil.copy2(item, target)


def merge_datasets(sources: Sequence[str | Path], out: str | Path) -> dict[str, Any]:
    """Join the finished episodes of ``sources`` into the dataset root ``out`` (see the module docstring).
    Returns the counts (linked now, already there) and the merged manifest's totals."""
    roots = [Path(s) for s in sources]
    if len(roots) < 2:
        raise DatasetError(f"expected at least two dataset roots to merge, got {len(roots)}")
    out = Path(out)
    if any(root.resolve() == out.resolve() for root in roots):
        raise DatasetError(f"{out}: the merged root must not be one of its sources")
    owner: dict[str, Path] = {}
    episodes = []
    for root in roots:
        for episode in finished_episodes(root):
            if episode.episode_id in owner:
                raise DatasetError(
                    f"{root}: episode {episode.episode_id} is also in {owner[episode.episode_id]}; "
                    "expected unique episode ids (collect the rounds with different --seed)"
                )
            owner[episode.episode_id] = root
            episodes.append(episode)
    dataset = DatasetRoot(out, merge_provenance(roots))
    dataset.cleanup()
    done = set(dataset.finished_episode_ids())
    linked = 0
    for episode in episodes:
        if episode.episode_id in done:
            continue
        final = out / EPISODES_DIR / episode.episode_id
        tmp = temp_episode_dir(final.parent, episode.episode_id)
        _link_tree(Path(episode.path), tmp)
        os.replace(tmp, final)
        linked += 1
    manifest = dataset.update_manifest()
    return {
        "root": str(out),
        "linked": linked,
        "skipped": len(episodes) - linked,
        "episodes": manifest["num_episodes"],
        "frames": manifest["num_frames"],
    }
