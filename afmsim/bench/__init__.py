"""afmsim bench: a seeded benchmark of AFM z controllers (docs/bench.md).

scenarios: the versioned, hashed specifications (public and held-out); controllers:
what a controller is to the bench and the reference designs (PI, PI + RC, H-infinity);
run: a run through Python, Gymnasium or FMUs; metrics: the figures of a saved run;
suite: results, the suite in parallel, the comparison table and figures.
"""
