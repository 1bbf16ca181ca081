"""Tuning of the RC's sample advances nb and nq by scanning (paper Section VI-B, item 3).

The paper's iterative search minimises the CSE: nq is swept at a fixed nb, the best
nq is kept and nb is swept, and so on until the pair settles; a full grid is the
other option. Scans run in parallel, on local processes by default or on a Dask
distributed cluster given its scheduler address; every result is appended to a JSON
file as it arrives, so a stopped search resumes where it stopped.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

from afmsim.experiments import StageDesign
from afmsim.scan import ScanConfig


@dataclass(frozen=True)
class TuneResult:
    nq: int
    nb: int
    cse: float
    force_deviation_rms_n: float


def evaluate(payload: tuple) -> TuneResult:
    """One scan with advances (nq, nb); runs in a worker process."""
    from afmsim.plant import Plant
    from afmsim.scan import scan

    nq, nb, cfg_dict, design, model = payload
    plant = Plant(model)
    cfg = ScanConfig(**{**cfg_dict, "nq": nq, "nb": nb, "rc": True,
                        "center_m": tuple(cfg_dict["center_m"])})
    d = StageDesign(design.g, design.kp, design.ki, design.q, design.b, nq=nq, nb=nb)
    r = scan(plant, cfg, design=d)
    return TuneResult(nq, nb, r.summary["cse"], r.summary["force_deviation_rms_n"])


class Store:
    """Results by (nq, nb), kept in a JSON-lines file that grows as they arrive."""

    def __init__(self, path: str | Path | None, config: dict):
        self.path = Path(path) if path else None
        self.results: dict[tuple[int, int], TuneResult] = {}
        config = json.loads(json.dumps(config))  # as it reads back (tuples become lists)
        self.config = config
        if self.path and self.path.is_file():
            lines = self.path.read_text().splitlines()
            head = json.loads(lines[0]) if lines else {}
            if head.get("config") != config:
                raise ValueError(f"{self.path} holds results of another scan configuration; "
                                 "remove it or choose another --results file")
            for line in lines[1:]:
                r = TuneResult(**json.loads(line))
                self.results[(r.nq, r.nb)] = r
        elif self.path:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text(json.dumps({"config": config}) + "\n")

    def add(self, r: TuneResult) -> None:
        self.results[(r.nq, r.nb)] = r
        if self.path:
            with self.path.open("a") as f:
                f.write(json.dumps(asdict(r)) + "\n")
                f.flush()
                os.fsync(f.fileno())


class _Runner:
    """Runs evaluations in parallel on local processes or a Dask cluster."""

    def __init__(self, workers: int | None, scheduler: str | None):
        self.scheduler = scheduler
        self.workers = workers or os.cpu_count() or 1
        self._client = None

    def __enter__(self) -> _Runner:
        if self.scheduler:
            from dask.distributed import Client

            self._client = Client(self.scheduler)
        else:
            self._pool = ProcessPoolExecutor(max_workers=self.workers)
        return self

    def __exit__(self, *exc) -> None:
        if self._client is not None:
            self._client.close()
        else:
            self._pool.shutdown()

    def map(self, payloads: list[tuple]) -> Iterable[TuneResult]:
        if self._client is not None:
            from dask.distributed import as_completed as dask_completed

            futures = self._client.map(evaluate, payloads, pure=False)
            for fut in dask_completed(futures):
                yield fut.result()
        else:
            futures = [self._pool.submit(evaluate, p) for p in payloads]
            for fut in as_completed(futures):
                yield fut.result()


def tune(design: StageDesign, cfg: ScanConfig, nq_range: tuple[int, int] = (1, 20),
         nb_range: tuple[int, int] = (1, 10), start: tuple[int, int] = (7, 4),
         grid: bool = False, results: str | Path | None = None, workers: int | None = None,
         scheduler: str | None = None, model: str | None = None,
         progress: Callable[[TuneResult], None] | None = None, max_rounds: int = 5
         ) -> tuple[tuple[int, int], dict[tuple[int, int], TuneResult]]:
    """Search (nq, nb) minimising the CSE; returns the best pair and every result."""
    if not (1 <= nq_range[0] <= nq_range[1] and 1 <= nb_range[0] <= nb_range[1]):
        raise ValueError(f"ranges nq={nq_range}, nb={nb_range} must be of whole numbers >= 1")
    cfg_dict = asdict(cfg)
    store = Store(results, {"scan": cfg_dict, "kp": design.kp, "ki": design.ki})
    nqs = list(range(nq_range[0], nq_range[1] + 1))
    nbs = list(range(nb_range[0], nb_range[1] + 1))

    def run(pairs: list[tuple[int, int]], runner: _Runner) -> None:
        todo = [p for p in pairs if p not in store.results]
        for r in runner.map([(nq, nb, cfg_dict, design, model) for nq, nb in todo]):
            store.add(r)
            if progress:
                progress(r)

    def best(pairs) -> tuple[int, int]:
        return min(pairs, key=lambda p: store.results[p].cse)

    with _Runner(workers, scheduler) as runner:
        if grid:
            pairs = [(q, b) for q in nqs for b in nbs]
            run(pairs, runner)
            return best(pairs), store.results
        nq, nb = start
        for _ in range(max_rounds):
            sweep_q = [(q, nb) for q in nqs]
            run(sweep_q, runner)
            nq_new = best(sweep_q)[0]
            sweep_b = [(nq_new, b) for b in nbs]
            run(sweep_b, runner)
            nb_new = best(sweep_b)[1]
            if (nq_new, nb_new) == (nq, nb):
                break
            nq, nb = nq_new, nb_new
        return (nq, nb), store.results


def planned_evaluations(grid: bool, nq_range: tuple[int, int], nb_range: tuple[int, int]
                        ) -> int:
    """An upper bound for the progress bar: the grid, or one round of the search."""
    nq = nq_range[1] - nq_range[0] + 1
    nb = nb_range[1] - nb_range[0] + 1
    return nq * nb if grid else nq + nb
