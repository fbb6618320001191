"""Two controllers compared seed by seed from per-trial reports already written.

    python benchmarks/montecarlo_compare.py --tag it3_traverse540 \
        --a benchmarks/results/montecarlo_factors_lcp_s34it3_traverse300_traverse_all.json.gz \
            benchmarks/results/montecarlo_factors_lcp_s34it3b_traverse240_traverse_all.json.gz \
        --b benchmarks/results/montecarlo_factors_lcp_s32rot_traverse700_traverse_all.json.gz
    python benchmarks/montecarlo_compare.py --smoke --a R.json.gz --b S.json.gz

A lever's run is often split by seeds over several device calls (`montecarlo_factors.py
--seeds ...`, one call's time limit), and its baseline is an earlier, larger run. This
pools each side's reports (`montecarlo_factors.py --save-reports` or `montecarlo.run`
reports, gzipped or not; a seed may appear once per side; one side's reports must share
scenario, plant, trial length and distributions, and both sides all but the plant),
keeps the seeds both sides ran, and compares them trial by trial (`montecarlo.paired`:
McNemar's exact sign test on success and on crashes). No trial is rerun: the figures
are those of the reports.
Writes benchmarks/results/montecarlo_compare_<tag>_<backend>.json: the files, the
common seeds' range and count, each side's plant, devices, seeds left out, and
successes, crashes and failed checks on the common seeds, and the paired comparison.
"""

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, write  # noqa: E402
from montecarlo_baseline import load_report  # noqa: E402

from dash_jax import montecarlo  # noqa: E402


def pooled(paths: list[str]) -> tuple[dict, dict]:
    """({seed: result} of the reports' trials, what they share: scenario, plant, trial
    length, distributions and devices). Raises ValueError when the reports differ in
    scenario, plant, trial length or distributions (e.g. two arms of
    `montecarlo_factors.py`), hold several weight variants, or repeat a seed."""
    rows, kinds, devices = {}, set(), set()
    for path in paths:
        rep = load_report(path)
        kinds.add((rep["scenario"], rep.get("plant"), rep["duration_s"],
                   repr(sorted(rep["distributions"].items()))))
        devices.add(rep["device"])
        for r in rep["results"]:
            if "variant" in r:
                raise ValueError(f"{path} holds several weight variants; compare one "
                                 "(`montecarlo.split_variants`)")
            if r["seed"] in rows:
                raise ValueError(f"seed {r['seed']} appears twice (again in {path})")
            rows[r["seed"]] = r
    if len(kinds) != 1:
        raise ValueError("the reports of one side differ in scenario, plant, trial length "
                         f"or distributions: {sorted(k[:3] for k in kinds)}")
    (scenario, plant, duration, dist), = kinds
    return rows, {"scenario": scenario, "plant": plant, "duration_s": duration,
                  "distributions": dist, "devices": sorted(devices)}


def compare(paths_a: list[str], paths_b: list[str]) -> dict:
    """The comparison of side a's and side b's reports on the seeds both ran: the same
    scenario, trial length and distributions (the plants may differ, e.g. MJX against
    LCP)."""
    (a, info_a), (b, info_b) = pooled(paths_a), pooled(paths_b)
    for key in ("scenario", "duration_s", "distributions"):
        if info_a[key] != info_b[key]:
            raise ValueError(f"the sides differ in {key}: {info_a[key]!r} against "
                             f"{info_b[key]!r}")
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise ValueError("the two sides have no seed in common")
    out = {"scenario": info_a["scenario"], "duration_s": info_a["duration_s"],
           "seeds": {"count": len(seeds), "first": seeds[0], "last": seeds[-1],
                     "contiguous": seeds[-1] - seeds[0] + 1 == len(seeds)}}
    common = {}
    for name, rows, info in (("a", a, info_a), ("b", b, info_b)):
        common[name] = [rows[s] for s in seeds]
        out[name] = {"plant": info["plant"], "devices": info["devices"],
                     "seeds_left_out": len(rows) - len(seeds),
                     "successes": sum(r["success"] for r in common[name]),
                     "crashes": sum(r["crashed"] for r in common[name]),
                     "failed_checks": montecarlo.rates(common[name])["failed_checks"]}
    out["paired"] = montecarlo.paired({"results": common["a"]}, {"results": common["b"]})
    return out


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
