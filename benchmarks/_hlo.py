"""Executed XLA operations of a compiled program, counted from its optimised HLO text.

A figure that does not depend on machine load: on the CPU a tick's time is set by the
number of small sequential operations (each a thunk of ~0.3 to 1 us), not by arithmetic.

Counting rules (`count`): every instruction of a computation that runs is one operation
(a fusion is one, whatever it fuses; reductions' and sorts' `to_apply` bodies are part
of their instruction), except the free ones (`FREE`: parameters, constants, tuples,
bitcasts); a `call` counts its callee; a `conditional` its largest branch; a `while`
its condition plus body, times its trip count. XLA records a trip count for loops it can
prove (`known_trip_count`, e.g. `lax.scan`); a data-dependent loop (`lax.while_loop`) is
counted at `dynamic_trips` (1 for a lower bound, the loop's budget for an upper bound),
and listed in `Count.dynamic_loops` with its operations per trip.
"""

from __future__ import annotations

import dataclasses
import json
import re

FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast",
        "after-all", "partition-id", "replica-id"}

_HEADER = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')


@dataclasses.dataclass
class Count:
    """ops: executed operations; dynamic_loops: [(loop name, ops per trip)] of the
    data-dependent loops (each counted at `dynamic_trips` trips)."""

    ops: int
    dynamic_loops: list


def _opcode(line: str):
    """(name, opcode, rest) of one HLO instruction line, or None."""
    line = line.strip()
    if line.startswith("ROOT "):
        line = line[5:]
    if " = " not in line:
        return None
    name, rhs = line.split(" = ", 1)
    rhs = rhs.lstrip()
    if rhs.startswith("("):  # tuple shape: skip to its closing parenthesis
        depth = 0
        for i, ch in enumerate(rhs):
            depth += ch == "("
            depth -= ch == ")"
            if depth == 0:
                rhs = rhs[i + 1:]
                break
    else:
        rhs = rhs.split(None, 1)[1] if " " in rhs else ""
    m = re.match(r"\s*([\w\-]+)\(", rhs)
    if m is None:
        return None
    return name.strip().lstrip("%"), m.group(1), rhs


def parse(text: str) -> tuple[dict, str]:
    """{computation name: [(instruction, opcode, rest)]} and the entry's name."""
    comps, entry, current = {}, None, None
    for line in text.splitlines():
        if current is None:
            m = _HEADER.match(line)
            if m and "=" not in line.split("{")[0].split("(")[0]:
                current = m.group(1)
                comps[current] = []
                if line.startswith("ENTRY"):
                    entry = current
            continue
        if line.strip() == "}":
            current = None
            continue
        ins = _opcode(line)
        if ins is not None:
            comps[current].append(ins)
    return comps, entry


def _attr(rest: str, key: str):
    m = re.search(key + r"=%?([\w.\-]+)", rest)
    return None if m is None else m.group(1)


def count(text: str, dynamic_trips: int = 1) -> Count:
    """Executed operations of the entry computation of optimised HLO `text`."""
    comps, entry = parse(text)
    dynamic = {}  # name -> ops per trip, each loop once however often it is entered

    def ops(comp: str) -> int:
        total = 0
        for name, op, rest in comps[comp]:
            if op in FREE:
                continue
            if op == "while":
                per_trip = ops(_attr(rest, "body")) + ops(_attr(rest, "condition"))
                trip = _TRIP.search(rest)
                if trip is None:
                    dynamic.setdefault(name, per_trip)
                total += (int(trip.group(1)) if trip else dynamic_trips) * per_trip + 1
            elif op == "call":
                total += ops(_attr(rest, "to_apply"))
            elif op == "conditional":
                m = re.search(r"branch_computations=\{([^}]*)\}", rest)
                names = ([b.strip().lstrip("%") for b in m.group(1).split(",")] if m else
                         [_attr(rest, "true_computation"), _attr(rest, "false_computation")])
                total += 1 + max(ops(b) for b in names if b)
            else:
                total += 1
        return total

    return Count(ops(entry), list(dynamic.items()))


def compiled_ops(jitted, *args) -> dict:
    """Operation counts of `jitted(*args)` (a jax.jit function), each data-dependent loop
    counted at one trip: the whole program, the number of such loops and the largest
    loops' operations per trip (in a controller tick the largest is the solver's
    iteration loop: its figure is the operations of one iteration)."""
    text = jitted.lower(*args).compile().as_text()
    low = count(text, 1)
    per_trip = sorted((p for _, p in low.dynamic_loops), reverse=True)
    return {"ops_dynamic_loops_once": low.ops,
            "dynamic_loops": len(low.dynamic_loops),
            "largest_dynamic_loop_ops_per_trip": per_trip[:6]}


if __name__ == "__main__":  # python benchmarks/_hlo.py FILE.hlo
    import sys

    with open(sys.argv[1]) as f:
        print(json.dumps(dataclasses.asdict(count(f.read())), indent=1))
