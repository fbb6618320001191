"""Two controllers compared seed by seed from per-trial reports already written.

    python benchmarks/montecarlo_compare.py --tag it3_traverse540 \
        --a benchmarks/results/montecarlo_factors_lcp_s34it3_traverse300_traverse_all.json.gz \
            benchmarks/results/montecarlo_factors_lcp_s34it3b_traverse240_traverse_all.json.gz \
        --b benchmarks/results/montecarlo_factors_lcp_s32rot_traverse700_traverse_all.json.gz
    python benchmarks/montecarlo_compare.py --smoke --a R.json.gz --b S.json.gz

A lever's run is often split by seeds over several device calls (`montecarlo_factors.py
--seeds ...`, one call's time limit), and its baseline is an earlier, larger run. This
pools each side's reports (`montecarlo_factors.py --save-reports` or `montecarlo.run`
reports, gzipped or not; a seed may appear once per side), keeps the seeds both sides
ran, and compares them trial by trial (`montecarlo.paired`: McNemar's exact sign test on
success and on crashes). No trial is rerun: the figures are those of the reports.
Writes benchmarks/results/montecarlo_compare_<tag>_<backend>.json: the files, the
common seeds' range and count, each side's successes, crashes and failed checks on
those seeds, and the paired comparison.
"""

import argparse
import gzip
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, write  # noqa: E402

from dash_jax import montecarlo  # noqa: E402


def load(path: str) -> dict:
    """A per-trial report (JSON, gzipped when the name ends in .gz)."""
    with (gzip.open(path, "rt") if path.endswith(".gz") else open(path)) as f:
        return json.load(f)


def pooled(paths: list[str]) -> tuple[dict, str, str]:
    """({seed: result} of the reports' trials, scenario, plant); raises ValueError when
    the reports are of different scenarios or plants, or one seed appears twice."""
    rows, kinds = {}, set()
    for path in paths:
        rep = load(path)
        kinds.add((rep["scenario"], rep.get("plant")))
        for r in rep["results"]:
            if r["seed"] in rows:
                raise ValueError(f"seed {r['seed']} appears twice (again in {path})")
            rows[r["seed"]] = r
    if len(kinds) != 1:
        raise ValueError(f"reports of different scenarios or plants: {sorted(kinds)}")
    (scenario, plant), = kinds
    return rows, scenario, plant


def compare(paths_a: list[str], paths_b: list[str]) -> dict:
    """The comparison of side a's and side b's reports on the seeds both ran (the same
    scenario; the plants may differ, e.g. MJX against LCP)."""
    (a, scenario, plant_a), (b, scenario_b, plant_b) = pooled(paths_a), pooled(paths_b)
    if scenario != scenario_b:
        raise ValueError(f"side a is {scenario!r}, side b {scenario_b!r}")
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise ValueError("the two sides have no seed in common")
    side = {}
    for name, rows in (("a", a), ("b", b)):
        mine = [rows[s] for s in seeds]
        checks = {}
        for r in mine:
            for c in r["failed_checks"]:
                checks[c] = checks.get(c, 0) + 1
        side[name] = {"successes": sum(r["success"] for r in mine),
                      "crashes": sum(r["crashed"] for r in mine), "failed_checks": checks}
    return {"scenario": scenario, "plants": {"a": plant_a, "b": plant_b},
            "seeds": {"count": len(seeds), "first": seeds[0], "last": seeds[-1],
                      "contiguous": seeds[-1] - seeds[0] + 1 == len(seeds)},
            **side,
            "paired": montecarlo.paired({"results": [a[s] for s in seeds]},
                                        {"results": [b[s] for s in seeds]})}


def main(argv=None):
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--a", nargs="+", required=True, help="side a's reports")
    parser.add_argument("--b", nargs="+", required=True, help="side b's reports")
    parser.add_argument("--tag", default="", help="suffix of the JSON name")
    args = parser.parse_args(argv)
    out = {"a_files": [os.path.basename(p) for p in args.a],
           "b_files": [os.path.basename(p) for p in args.b], **compare(args.a, args.b)}
    s, a, b, p = out["seeds"], out["a"], out["b"], out["paired"]
    print(f"seeds {s['first']} to {s['last']} ({s['count']}): a {a['successes']} / "
          f"{a['crashes']}, b {b['successes']} / {b['crashes']} (successes / crashes); "
          f"success p = {p['success']['sign_test_p']:.3g}, crashes p = "
          f"{p['crashed']['sign_test_p']:.3g}")
    write(f"montecarlo_compare{'_' + args.tag if args.tag else ''}", out, args)


if __name__ == "__main__":
    main()
