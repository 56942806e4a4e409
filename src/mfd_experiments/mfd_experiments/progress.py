"""Progress of many runs on a terminal: one bar overall, one per running run with its solve times (tqdm).

Runs report events (`start`, `solving`, `step`, `done`) with `ProgressBoard.handle`
from wherever they run (the executors forward them from worker processes);
`finish` prints one line per finished run.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from mfd_experiments.run import RunOutput, RunSpec


class ProgressBoard:
    """tqdm bars: one overall (runs), one per running run (steps, solver time)."""

    def __init__(self, specs: list[RunSpec], disable: bool = False):
        self.disable = disable
        self.overall = tqdm(total=len(specs), desc="runs", unit="run", position=0, disable=disable, dynamic_ncols=True)
        self.bars: dict[str, tqdm] = {}
        self.solve_times: dict[str, list] = {}
        self.finished: set[str] = set()
        self._free = []  # bar positions to reuse
        self._next = 1
        self.steps = 0

    def _position(self) -> int:
        if self._free:
            return self._free.pop(0)
        self._next += 1
        return self._next - 1

    def handle(self, key: str, label: str, event: str, data: dict) -> None:
        if key in self.finished:
            return  # a late message from a run already reported done
        if event == "start":
            pos = self._position()
            self.bars[key] = tqdm(
                total=data["total"], desc=label, unit="step", position=pos, leave=False,
                disable=self.disable, dynamic_ncols=True,
            )
            self.bars[key].pos_ = pos
            self.solve_times[key] = []
        elif event == "done" and key in self.bars:
            self._release(key)
        elif event == "solving" and key in self.bars:
            self.bars[key].set_postfix_str(f"open loop: solving H={data['horizon']}", refresh=True)
        elif event == "step" and key in self.bars:
            bar, times = self.bars[key], self.solve_times[key]
            self.steps += 1
            if data.get("solved"):
                times.append(data["solve_time_s"])
            if times:
                bar.set_postfix_str(
                    f"solve {times[-1]:.3f}s (median {float(np.median(times)):.3f}s, max {max(times):.3f}s)"
                    + ("" if data.get("source") in ("solve", "plan") else f" [{data.get('source')}]"),
                    refresh=False,
                )
            bar.update(1)

    def _release(self, key: str) -> None:
        bar = self.bars.pop(key, None)
        if bar is not None:
            self._free.append(bar.pos_)
            self._free.sort()
            bar.close()

    def finish(self, out: RunOutput) -> None:
        key = out.spec.key
        self.finished.add(key)
        self._release(key)
        if out.error:
            msg = f"{out.spec.label}: FAILED: {out.error}"
        else:
            r = out.row
            msg = (
                f"{out.spec.label}: {r['steps']} steps, avg total {r['avg_total_min']:.2f} min "
                f"(travel {r['avg_travel_min']:.2f}, waiting {r['avg_waiting_min']:.2f}), "
                f"solve median {r['solve_time_median_s']:.3f}s max {r['solve_time_max_s']:.3f}s, "
                f"wall {r['wall_time_s']:.1f}s"
            )
        if not self.disable:
            tqdm.write(msg)
        self.overall.set_postfix_str(f"{self.steps} steps", refresh=False)
        self.overall.update(1)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.overall.close()
