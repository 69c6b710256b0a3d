"""``wme bench peers``: d3rlpy's TD3+BC / IQL / CQL on wme's datasets, evaluated as ``wme train`` is, and one
report beside ``wme bench d4rl`` grids (:func:`wme.bench.peers.grid.run_peers_grid`)."""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
from typing import Literal, Optional

from wme.bench.peers.algos import PeerName


@dataclasses.dataclass(frozen=True)
class BenchPeers:
    """Trains d3rlpy's offline RL algorithms (TD3+BC, IQL, CQL, each with its paper's settings) on wme's dataset
    files, evaluated on the same real episodes at the same update counts as `wme train --preset PRESET`, and
    writes report.md / report.json / report.png with the wme grids of --wme beside them. Re-running with the
    same --out resumes. The d3rlpy backend needs the optional extra: pip install 'wme[fqe]'."""

    algos: tuple[PeerName, ...] = ("td3bc", "iql")
    """Peer algorithms."""
    datasets: tuple[str, ...] = ("hopper-medium", "walker2d-medium", "walker2d-medium-expert")
    """Dataset names in the cache or paths (build them first: `wme data build hopper-medium`)."""
    seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    """Seeds (one cell each per peer and dataset)."""
    steps: Optional[int] = None
    """Updates per cell (default: the preset's, 240000 for cpu, evaluated where wme train evaluates)."""
    preset: Literal["smoke", "cpu", "paper"] = "cpu"
    """The `wme train` preset whose evaluation protocol (points, episodes) the peers follow."""
    workers: int = 1
    """Cells at once in spawned processes (each on one torch thread; 1: in turn, in this process)."""
    out: Optional[str] = None
    """Output directory (default runs/peers-PRESET); re-running resumes."""
    wme: tuple[str, ...] = ()
    """`wme bench d4rl` output directories whose finished cells are reported beside the peers."""
    progress: bool = True
    """Progress bars and one line per finished cell."""
    report_only: bool = False
    """Run nothing: write the report of the cells finished so far."""
    backend: Literal["d3rlpy", "jax"] = "d3rlpy"
    """The peers' implementation: d3rlpy's, or wme's JAX one of the same algorithm (td3bc and iql; checked
    against d3rlpy update for update; needs no torch)."""

    def run(self, command: str) -> int:
        from wme.bench.peers.grid import run_peers_grid
        from wme.bench.peers.report import report_markdown

        if not self.progress:  # the CLI shows wme's INFO records (wme.cli.conventions.setup_logging): not these
            logging.getLogger("wme").setLevel(logging.WARNING)
        out = self.out or os.path.join("runs", f"peers-{self.preset}")
        report = run_peers_grid(self.algos, self.datasets, self.seeds, self.preset, out, steps=self.steps,
                                workers=self.workers, progress=self.progress, wme_dirs=self.wme,
                                report_only=self.report_only, backend=self.backend)
        sys.stdout.write(report_markdown(report))
        print(f"wrote {os.path.join(out, 'report.md')}, report.json and report.png")
        failed = any(v["errors"] for r in report["rows"].values() for v in r["methods"].values())
        return 1 if failed and not self.report_only else 0
