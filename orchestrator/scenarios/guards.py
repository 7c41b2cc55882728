"""Checks of a scenario beyond field types: strict masks, layouts that can exist, and size and
cost guards that refuse a run before it starts, with the estimate and the field to change.

Called by :func:`orchestrator.scenarios.schema.validate`; every error names the field as written in
the scenario file (docs/scenarios.md).
"""
from __future__ import annotations

import math

from fmus.common import params as table

__all__ = ["LIMITS", "MAX_DEPTH", "MAX_INT", "MAX_SEED", "check_depth", "check_top_level", "check_mask", "check_fields", "min_cover",
           "estimate", "check_cost"]

#: ceilings of one run; each error names the field that moves the estimate
LIMITS = {
    "ticks": 1_000_000,         # base steps of the master (about 8 min at 0.5 ms per tick)
    "memory_bytes": 2 * 2**30,  # recorders, grid arrays and FMU variable tables, estimated
    "csv_bytes": 1 * 2**30,     # results.csv, estimated at 20 bytes per value
}

TOP_LEVEL = ("name", "description", "units", "length_unit")

#: deepest nesting of tables and lists a scenario may have (the file 1, a section 2, a list
#: field 3, the mask's rows and an exit's table 4, their values 5); deeper input is refused
#: before anything recurses into it
MAX_DEPTH = 8
#: largest magnitude of an integer field (counts, factors): 2**53, exact as a float too
MAX_INT = 2**53
#: largest layout seed: the table's (seeds are stored as 64-bit integers: the results store,
#: summary.json)
MAX_SEED = table.row("run.seed").hi


def check_depth(data, fail, limit: int = MAX_DEPTH) -> None:
    """Refuse tables and lists nested deeper than ``limit`` (walked without recursion)."""
    stack = [(data, 1)]
    while stack:
        v, d = stack.pop()
        if d > limit:
            fail(f"nested more than {limit} levels deep (tables and lists); a scenario needs "
                 "at most 5")
        if isinstance(v, dict):
            stack.extend((x, d + 1) for x in v.values())
        elif isinstance(v, list):
            stack.extend((x, d + 1) for x in v)


def check_top_level(data: dict, sections, fail) -> None:
    """Unknown top-level keys and sections given as plain values are refused."""
    for key, v in data.items():
        if key in sections:
            if not isinstance(v, dict):
                fail(f"[{key}] must be a table (section), got {key} = {v!r}")
        elif key not in TOP_LEVEL:
            if isinstance(v, dict):
                fail(f"unknown section [{key}] (known: {', '.join(sorted(sections))})")
            fail(f"unknown top-level key {key!r} (known: {', '.join(TOP_LEVEL)} and the sections "
                 f"{', '.join(sorted(sections))})")


def check_mask(s: dict, fail) -> None:
    """``surface.mask``: rows north to south, each of ``surface.cols`` booleans (true/false or
    1/0 integers); anything else (strings, 2, -1, 0.5, ragged rows) is refused."""
    m = s.get("mask")
    if m is None:
        return
    n, rows = s["cols"], s["rows"]
    if not isinstance(m, list) or len(m) != rows:
        fail(f"surface.mask must list surface.rows = {rows} rows (north to south), got "
             f"{len(m) if isinstance(m, list) else repr(m)}")
    for r, row in enumerate(m):
        if not isinstance(row, list) or len(row) != n:
            fail(f"surface.mask row {r + 1} must list surface.cols = {n} cells, got "
                 f"{len(row) if isinstance(row, list) else repr(row)}")
        for c, v in enumerate(row):
            if not (isinstance(v, bool) or (isinstance(v, int) and v in (0, 1))):
                fail(f"surface.mask row {r + 1}, column {c + 1} = {v!r}: must be true/false (or 1/0)")
    if not any(bool(v) for row in m for v in row):
        fail("surface.mask has no present cell")


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_fields(data: dict, fail) -> None:
    """Field values whose check needs more than one field or a list's elements (a list's range
    is its row's in the table of parameters)."""
    r, o, c, s = data["run"], data["objects"], data["controller"], data["surface"]
    a = data["actuators"]
    if a["z_start"] > s["stroke"]:
        fail(f"actuators.z_start = {a['z_start']!r} must be <= surface.stroke = {s['stroke']!r} "
             "(heights are in [0, stroke])")
    snaps = r["snapshots"]
    if not all(_number(v) for v in snaps):
        fail(f"run.snapshots = {snaps!r} must be numbers (s)")
    row = table.row("run.snapshots")
    bad = [v for v in snaps if not table.in_range(row, v)]
    if bad:
        fail(f"run.snapshots = {snaps!r}: {bad[0]!r} s is before the start (times "
             f"{table.range_text(row)} s; times after run.stop_time are skipped and said so)")
    if len(snaps) > 12:
        fail(f"run.snapshots lists {len(snaps)} times; at most 12 fit one surface.png")
    tp = c.get("target_point")
    if tp is not None and (len(tp) != 2 or not all(_number(v) for v in tp)):
        fail(f"controller.target_point = {tp!r} must be [x, y] (length unit)")
    if o["layout"] == "explicit":
        for k in ("x0", "y0"):
            if o.get(k) is not None and not all(_number(v) for v in o[k]):
                fail(f"objects.{k} = {o[k]!r} must be numbers (length unit)")
    for k, e in enumerate(s["exits"]):
        if isinstance(e, dict) and "side" in e and e["side"] not in ("W", "E", "S", "N"):
            fail(f"surface.exits[{k}].side = {e['side']!r} must be one of 'W', 'E', 'S', 'N'")


def min_cover(mask) -> int:
    """Fewest objects with one in every column and every row that has a present cell: the
    minimum edge cover of the bipartite column-row graph, vertices minus a maximum matching."""
    n = len(mask)
    m = len(mask[0]) if n else 0
    adj = [[j for j in range(m) if mask[i][j]] for i in range(n)]
    cols = [i for i in range(n) if adj[i]]
    rows = {j for i in cols for j in adj[i]}
    match = {}  # row -> column

    def augment(i, seen):
        for j in adj[i]:
            if j not in seen:
                seen.add(j)
                if j not in match or augment(match[j], seen):
                    match[j] = i
                    return True
        return False

    size = sum(augment(i, set()) for i in cols)
    return len(cols) + len(rows) - size


def estimate(data: dict, base_step: float, dec_controller: int) -> dict:
    """Ticks, memory and CSV size of one run of a scenario (orders of magnitude, to refuse runs
    that cannot finish or fit; docs/scenarios.md)."""
    s, o, r = data["surface"], data["objects"], data["run"]
    n, m = s["cols"], s["rows"]
    cells = n * m
    nodes = (n + 1) * (m + 1)
    K = o["count"]
    ticks = round(r["stop_time"] / base_step)
    samples = ticks // dec_controller + 1
    # recorders: objects (5 fields) + 3 extras, and the actuator heights, as float64
    rec = samples * (5 * K + 3 + nodes) * 8
    # grid and block arrays (masks, heights, slopes, per-object state), three components
    arrays = 3 * (cells * 64 + nodes * 64 + K * 256)
    # FMU model descriptions: about 2 kB of Python objects per variable, three FMUs
    fmu_vars = (4 * nodes + 12 * K + 60) * 2048
    csv_rows = ticks // r["record_every"] + 1
    return {"ticks": ticks, "samples": samples, "memory_bytes": rec + arrays + fmu_vars,
            "csv_bytes": csv_rows * (1 + 5 * K + 3) * 20, "cells": cells, "nodes": nodes}


def _size(b: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if b < 1000:
            return f"{b:.3g} {unit}"
        b /= 1000
    return f"{b:.3g} PB"


def check_cost(data: dict, base_step: float, dec_controller: int, fail) -> dict:
    """Refuse a run over :data:`LIMITS`, naming the estimate and the fields that set it."""
    e = estimate(data, base_step, dec_controller)
    r, c = data["run"], data["controller"]
    if e["ticks"] > LIMITS["ticks"]:
        fail(f"run.stop_time = {r['stop_time']!r} s at a base step of {base_step:.3g} s "
             f"(controller.rate_hz = {c['rate_hz']!r}, measurement.rate_hz = "
             f"{data['measurement']['rate_hz']!r}, run.plant_substeps = {r['plant_substeps']!r}) "
             f"is {e['ticks']:.3g} steps, over the limit of {LIMITS['ticks']:.3g}: lower "
             "run.stop_time or the rates")
    if e["memory_bytes"] > LIMITS["memory_bytes"]:
        fail(f"the run needs about {_size(e['memory_bytes'])} of memory ({e['samples']:.3g} samples "
             f"from run.stop_time = {r['stop_time']!r} s at controller.rate_hz = {c['rate_hz']!r}, "
             f"{e['nodes']} actuators from surface.cols × surface.rows = "
             f"{data['surface']['cols']} × {data['surface']['rows']}, objects.count = "
             f"{data['objects']['count']}), over the limit of {_size(LIMITS['memory_bytes'])}: "
             "lower one of them")
    if e["csv_bytes"] > LIMITS["csv_bytes"]:
        fail(f"results.csv would be about {_size(e['csv_bytes'])} ({e['ticks']:.3g} steps, "
             f"run.record_every = {r['record_every']}), over the limit of "
             f"{_size(LIMITS['csv_bytes'])}: raise run.record_every")
    return e
