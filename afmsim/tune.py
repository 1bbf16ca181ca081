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
import warnings
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from afmsim import parallel
from afmsim.design import StageDesign
from afmsim.instrument import load as load_instrument
from afmsim.metrics import ContactLawWarning
from afmsim.raster import ScanConfig


@dataclass(frozen=True)
class TuneResult:
    nq: int
    nb: int
    cse: float
    true_force_deviation_rms_n: float
    contact_guard_periods: int = 0  # servo periods beyond the contact law's range


def evaluate(payload: tuple) -> TuneResult:
    """One scan with advances (nq, nb); runs in a worker process."""
    from afmsim.plant import Plant
    from afmsim.scan import scan

    nq, nb, cfg_dict, design, model, probe, instrument = payload
    plant = Plant(model, probe=probe, instrument=instrument)
    cfg = ScanConfig(**{**cfg_dict, "nq": nq, "nb": nb, "rc": True,
                        "center_m": tuple(cfg_dict["center_m"])})
    with warnings.catch_warnings():  # the guard's count is in the result
        warnings.simplefilter("ignore", ContactLawWarning)
        r = scan(plant, cfg, design=design.with_advances(nq, nb))
    return TuneResult(nq, nb, r.summary["cse"], r.summary["true_force_deviation_rms_n"],
                      r.summary["contact_guard_periods"])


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


def check_workers(workers: int | None) -> None:
    """A count of local processes: None (the machine's cores) or at least 1."""
    if workers is not None and not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"workers = {workers}: the local processes must be at least 1 "
                         "(or left out for one per core)")


def check_lines(lines: int) -> None:
    """Tuning compares scans of at least 2 lines: the RC acts from the second line on."""
    if lines < 2:
        raise ValueError(f"tuning needs scans of at least 2 lines (got {lines}): the RC "
                         "acts from the second line on, so one line cannot tell advances apart")


def check_scheduler(scheduler: str | None, timeout_s: float = 10.0) -> None:
    """A Dask scheduler's address that answers (None: local processes, nothing to check),
    checked before any work: Dask installed, and a client connects and closes."""
    if scheduler:
        parallel.dask_client(scheduler, timeout_s).close()


class _Runner:
    """Runs evaluations in parallel on local processes or a Dask cluster."""

    timeout_s = 10.0  # for the scheduler to answer

    def __init__(self, workers: int | None, scheduler: str | None):
        self.scheduler = scheduler
        self.workers = workers or os.cpu_count() or 1
        self._client = None

    def __enter__(self) -> _Runner:
        if self.scheduler:
            self._client = parallel.dask_client(self.scheduler, self.timeout_s)
        else:  # spawned, deaf to Ctrl-C: the parent stops the search and keeps the results
            self._pool = parallel.spawn_pool(self.workers)
        return self

    def __exit__(self, *exc) -> None:
        if self._client is not None:
            self._client.close()
        elif exc[0] is not None:  # interrupted or failed: the scans not finished are dropped
            self._pool.terminate()
            self._pool.join()
        else:
            self._pool.close()
            self._pool.join()

    def map(self, payloads: list[tuple]) -> Iterable[TuneResult]:
        if self._client is not None:
            from dask.distributed import as_completed as dask_completed

            futures = self._client.map(evaluate, payloads, pure=False)
            for fut in dask_completed(futures):
                yield fut.result()
        else:
            yield from self._pool.imap_unordered(evaluate, payloads)


@dataclass(frozen=True)
class TuneOutcome:
    """The search's answer: the best pair, every result, the path of the search (the
    best pair after each sweep), the ranges searched in the end, and one line for each
    edge of the range on which the best pair lies (empty if inside)."""

    best: tuple[int, int]
    results: dict[tuple[int, int], TuneResult]
    path: list[tuple[int, int]]
    nq_range: tuple[int, int]
    nb_range: tuple[int, int]
    edge_notes: list[str]


def advance_limits(design: StageDesign, ticks_per_line: int) -> tuple[int, int]:
    """How far the search may widen: nq up to twice q's delay plus 10 samples (beyond,
    the advanced q lags or leads by more than its own delay), nb up to 30, and both
    within the line: nq + nb < ticks_per_line."""
    delay = design.q_design.delay_samples if design.q_design is not None else 20.0
    nq_max = min(int(2 * delay) + 10, ticks_per_line // 2)
    nb_max = min(30, ticks_per_line - nq_max - 1)
    return nq_max, nb_max


def _ranges(design: StageDesign, cfg: ScanConfig, nq_range: tuple[int, int] | None,
            nb_range: tuple[int, int] | None, start: tuple[int, int] | None, grid: bool,
            ticks_per_line: int | None
            ) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int], tuple[int, int]]:
    """The ranges searched first and the start (tune's defaults where not given),
    checked (check_ranges), and how far the search may widen them (advance_limits):
    returns nq_range, nb_range, start and (nq_max, nb_max)."""
    if ticks_per_line is None:
        ticks_per_line = cfg.ticks_per_line(design.g.dt)
    nq_max, nb_max = advance_limits(design, ticks_per_line)
    if nq_range is None:
        nq_range = (max(1, design.nq - 10), min(nq_max, design.nq + 10))
    if nb_range is None:
        nb_range = (1, min(nb_max, max(10, 2 * design.nb)))
    nq_range, nb_range = tuple(nq_range), tuple(nb_range)
    check_ranges(nq_range, nb_range, ticks_per_line, grid)
    if start is None:
        start = (min(max(design.nq, nq_range[0]), nq_range[1]),
                 min(max(design.nb, nb_range[0]), nb_range[1]))
    return nq_range, nb_range, start, (nq_max, nb_max)


class _Search:
    """The scans of a search: runs the pairs not in the store yet on the runner, adds
    their results to the store as they arrive and reports progress (tune's)."""

    def __init__(self, store: Store, runner: _Runner, payload: tuple,
                 progress: Callable[[TuneResult | None, int, int], None] | None):
        self.store, self.runner, self.payload, self.progress = store, runner, payload, progress
        self.planned: set[tuple[int, int]] = set(store.results)
        self.done = len(store.results)

    def run(self, pairs: list[tuple[int, int]]) -> None:
        self.planned.update(pairs)
        if self.progress:
            self.progress(None, self.done, len(self.planned))
        todo = [p for p in dict.fromkeys(pairs) if p not in self.store.results]
        for r in self.runner.map([(nq, nb, *self.payload) for nq, nb in todo]):
            self.store.add(r)
            self.done += 1
            if self.progress:
                self.progress(r, self.done, len(self.planned))

    def best(self, pairs: Iterable[tuple[int, int]]) -> tuple[int, int]:
        return min(pairs, key=lambda p: self.store.results[p].cse)


def _widen(v: int, lo: int, hi: int, lowest: int, highest: int) -> tuple[int, int]:
    """The range lo .. hi widened by its width at the edge v lies on, within lowest ..
    highest (unchanged if v lies inside or on an edge at that limit)."""
    w = hi - lo + 1
    if v == hi < highest:
        return lo, min(highest, hi + w)
    if v == lo > lowest:
        return max(lowest, lo - w), hi
    return lo, hi


def _iterate(search: _Search, start: tuple[int, int], nq_range: tuple[int, int],
             nb_range: tuple[int, int], limits: tuple[int, int], max_rounds: int,
             widen: bool) -> tuple[tuple[int, int], list[tuple[int, int]], tuple[int, int],
                                   tuple[int, int]]:
    """The paper's iterative search: nq swept at a fixed nb, then nb at the best nq,
    ranges widened at an edge the best pair lies on, until the pair settles or after
    max_rounds rounds without widening. Returns the pair, the path and the final ranges."""
    (lo_q, hi_q), (lo_b, hi_b), (nq_max, nb_max) = nq_range, nb_range, limits
    nq, nb = start
    path: list[tuple[int, int]] = []
    for _ in range(max_rounds * 4):
        sweep_q = [(q, nb) for q in range(lo_q, hi_q + 1)]
        search.run(sweep_q)
        nq_new = search.best(sweep_q)[0]
        sweep_b = [(nq_new, b) for b in range(lo_b, hi_b + 1)]
        search.run(sweep_b)
        nb_new = search.best(sweep_b)[1]
        path.append((nq_new, nb_new))
        widened = False
        if widen:
            ranges = (lo_q, hi_q), (lo_b, hi_b)
            lo_q, hi_q = _widen(nq_new, lo_q, hi_q, 1, nq_max)
            lo_b, hi_b = _widen(nb_new, lo_b, hi_b, 0, nb_max)
            widened = ((lo_q, hi_q), (lo_b, hi_b)) != ranges
        if (nq_new, nb_new) == (nq, nb) and not widened:
            break
        nq, nb = nq_new, nb_new
        if len(path) >= max_rounds and not widened:
            break
    return (nq, nb), path, (lo_q, hi_q), (lo_b, hi_b)


def _edge_notes(found: tuple[int, int], nq_range: tuple[int, int], nb_range: tuple[int, int],
                limits: tuple[int, int]) -> list[str]:
    """One line for each range on whose edge the best pair lies, saying whether that
    edge is the widening limit."""
    notes = []
    for name, v, (lo, hi), lim_lo, lim_hi in (("nq", found[0], nq_range, 1, limits[0]),
                                              ("nb", found[1], nb_range, 0, limits[1])):
        if v in (lo, hi) and lo != hi:
            at = "lower" if v == lo else "upper"
            limit = (v == lo and v <= lim_lo) or (v == hi and v >= lim_hi)
            notes.append(f"the best {name} = {v} lies on the {at} edge of the range "
                         f"{lo} .. {hi}" + (" (the widening limit)" if limit else
                                            "; a wider range may find a better one"))
    return notes


def tune(design: StageDesign, cfg: ScanConfig, nq_range: tuple[int, int] | None = None,
         nb_range: tuple[int, int] | None = None, start: tuple[int, int] | None = None,
         grid: bool = False, results: str | Path | None = None, workers: int | None = None,
         scheduler: str | None = None, model: str | None = None,
         progress: Callable[[TuneResult | None, int, int], None] | None = None,
         max_rounds: int = 5,
         widen: bool = True, ticks_per_line: int | None = None,
         probe: dict | None = None, instrument: Any = None) -> TuneOutcome:
    """Search (nq, nb) minimising the CSE. Ranges default to the design's advances +-10
    (nq) and 1 .. max(10, 2 nb) (nb); start defaults to the design's pair. When the best
    pair lies on an edge of a range, the iterative search widens that edge (by the
    range's width, up to advance_limits) and goes on; what stays on an edge is said in
    edge_notes. progress(result, done, planned) after each scan (result None when a sweep
    is planned, before it starts), planned the number of
    scans known to be needed so far (it grows when a sweep or a widening is planned).
    probe: overrides of the plant's probe configuration (afmsim.Plant's probe=), such as
    the tip's; the results file records them, and refuses results of another.
    instrument: afmsim.Plant's instrument= (a preset's name, a JSON file or an Instrument),
    recorded by name in the results file likewise."""
    check_workers(workers)
    check_lines(cfg.lines)
    nq_range, nb_range, start, limits = _ranges(design, cfg, nq_range, nb_range, start, grid,
                                                ticks_per_line)
    cfg_dict = asdict(cfg)
    probe = dict(probe or {})
    header = {"scan": cfg_dict, "design": design.as_dict(), "probe": probe}
    inst = load_instrument(instrument)
    if not inst.is_ideal:  # (a results file of the ideal instrument keeps its header)
        header["instrument"] = inst.label
    store = Store(results, header)
    with _Runner(workers, scheduler) as runner:
        search = _Search(store, runner, (cfg_dict, design, model, probe, inst), progress)
        if grid:
            (lo_q, hi_q), (lo_b, hi_b) = nq_range, nb_range
            pairs = [(q, b) for q in range(lo_q, hi_q + 1) for b in range(lo_b, hi_b + 1)]
            search.run(pairs)
            found = search.best(pairs)
            path = [found]
        else:
            found, path, nq_range, nb_range = _iterate(search, start, nq_range, nb_range,
                                                       limits, max_rounds, widen)
    # in (nq, nb) order, not in the order the parallel scans finished: the same outcome
    # (and the arrays reproduce saves from it) whatever the workers
    return TuneOutcome(found, dict(sorted(store.results.items())), path, nq_range, nb_range,
                       _edge_notes(found, nq_range, nb_range, limits))


def check_ranges(nq_range: tuple[int, int], nb_range: tuple[int, int], ticks_per_line: int,
                 grid: bool, max_grid: int = 2000) -> None:
    """Refuse ranges that are not whole numbers in order, advances that do not fit the
    line (nq + nb < ticks_per_line) and grids of more than max_grid scans."""
    if not (1 <= nq_range[0] <= nq_range[1] and 0 <= nb_range[0] <= nb_range[1]):
        raise ValueError(f"ranges nq = {nq_range[0]} .. {nq_range[1]} (from 1) and nb = "
                         f"{nb_range[0]} .. {nb_range[1]} (from 0) must be whole numbers, "
                         "low to high")
    if nq_range[1] + nb_range[1] >= ticks_per_line:
        raise ValueError(f"advances nq up to {nq_range[1]} and nb up to {nb_range[1]} do not "
                         f"fit a line of {ticks_per_line} servo ticks (nq + nb must be < "
                         f"{ticks_per_line})")
    if grid:
        n = (nq_range[1] - nq_range[0] + 1) * (nb_range[1] - nb_range[0] + 1)
        if n > max_grid:
            raise ValueError(f"a grid of {n} scans is more than {max_grid}: narrow the ranges")
