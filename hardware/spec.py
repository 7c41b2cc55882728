"""The protocol and layout specification, read once from ``protocol_spec.toml``.

Both sides follow this file: the Python protocol builds its struct layouts from it, and
``generate_header`` writes the firmware's C header from it (see ``hardware/build.py``).
"""
from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from .prototype import PROTOTYPE_PATH, Prototype, load_prototype

__all__ = ["SPEC_PATH", "FieldSpec", "MessageSpec", "Spec", "load_spec", "generate_header",
           "markdown_tables", "prototype_tables", "encoded_size"]

SPEC_PATH = Path(__file__).with_name("protocol_spec.toml")

_CTYPES = {
    "u8": ("uint8_t", "B", 1),
    "u16": ("uint16_t", "H", 2),
    "i16": ("int16_t", "h", 2),
    "u32": ("uint32_t", "I", 4),
    "f32": ("float", "f", 4),
}
#: field counts that depend on the build's law layout (hardware/lawspec.py)
LAYOUT_COUNTS = ("block", "nodes")


def encoded_size(payload: int, header: int = 3, crc: int = 2) -> int:
    """Bytes of a frame with ``payload`` bytes on the wire: COBS (one byte per 254, at least one)
    of header + payload + CRC, and the 0x00 delimiter."""
    body = header + payload + crc
    return body + body // 254 + 1 + 1


@dataclass(frozen=True)
class FieldSpec:
    name: str
    type: str
    count: int | str        # an int, or one of LAYOUT_COUNTS before a layout resolves it

    @property
    def size(self) -> int:
        if isinstance(self.count, str):
            raise ValueError(f"field {self.name}: count {self.count!r} needs a law layout")
        return _CTYPES[self.type][2] * self.count


@dataclass(frozen=True)
class MessageSpec:
    name: str
    id: int
    dir: str
    fields: tuple[FieldSpec, ...]
    reply: str | None

    @property
    def struct_format(self) -> str:
        return "<" + "".join(f"{f.count}{_CTYPES[f.type][1]}" for f in self.fields)

    @property
    def size(self) -> int:
        return sum(f.size for f in self.fields)

    @property
    def sized_by_layout(self) -> bool:
        return any(isinstance(f.count, str) for f in self.fields)

    def resolve(self, counts: dict[str, int]) -> "MessageSpec":
        """This message with the layout counts (``block``, ``nodes``) filled in."""
        if not self.sized_by_layout:
            return self
        return MessageSpec(self.name, self.id, self.dir,
                           tuple(FieldSpec(f.name, f.type, counts[f.count] if isinstance(f.count, str) else f.count)
                                 for f in self.fields), self.reply)


@dataclass(frozen=True)
class Spec:
    """The merged specification. ``messages`` are resolved with the default law layout (the
    prototype with ``[law] default_objects``); ``templates`` keep the layout counts symbolic
    (:meth:`messages_for` resolves them for another layout)."""
    raw: dict
    messages: dict[str, MessageSpec]
    reject: dict[str, int]
    actuators: tuple[tuple[int, int], ...]
    cells: tuple[tuple[int, int], ...]
    cell_corners: tuple[tuple[int, int, int, int], ...]
    hash: int
    templates: dict[str, MessageSpec]
    default_counts: dict[str, int]

    def __getitem__(self, key):
        return self.raw[key]

    def messages_for(self, counts: dict[str, int]) -> dict[str, MessageSpec]:
        """Every message with the layout counts ``counts`` (keys: ``block``, ``nodes``)."""
        return {k: m.resolve(counts) for k, m in self.templates.items()}

    def max_encoded_to_board(self, messages: dict[str, MessageSpec] | None = None) -> int:
        """The longest chunk the firmware accepts: [protocol] max_encoded_to_board, or the
        longest PC -> board frame of the layout (without its delimiter) if that is longer."""
        ms = self.messages if messages is None else messages
        longest = max(encoded_size(m.size) - 1 for m in ms.values() if m.dir == "to_board")
        return max(self.raw["protocol"]["max_encoded_to_board"], longest)

    @property
    def n_actuators(self) -> int:
        return len(self.actuators)

    def by_id(self, msg_id: int) -> MessageSpec | None:
        for m in self.messages.values():
            if m.id == msg_id:
                return m
        return None


def _corners(cell: tuple[int, int]) -> tuple[tuple[int, int], ...]:
    i, j = cell
    return ((i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1))  # Z1..Z4, counter-clockwise from SW


def _tenths(value_mm: float, what: str) -> int:
    q = round(value_mm * 10)
    if abs(q - value_mm * 10) > 1e-6:
        raise ValueError(f"{what} = {value_mm} mm is not a whole number of 0.1 mm (the wire's unit)")
    return q


def prototype_tables(proto: Prototype) -> dict:
    """The prototype's layout and limits as the spec's [surface], [actuator] and [safety]
    tables, in the wire's units (0.1 mm, 0.1 mm/s)."""
    return {
        "surface": {"name": proto.name, "n": proto.n, "m": proto.m,
                    "present_cells": [list(c) for c in proto.cells],
                    "actuators": [list(a) for a in proto.nodes], "pins": list(proto.pins)},
        "actuator": {"model": proto.actuator_model, "stroke": _tenths(proto.stroke_mm, "stroke_mm"),
                     "speed": _tenths(proto.speed_mm_s, "speed_mm_s"), "pulse_min_us": proto.pulse_min_us,
                     "pulse_max_us": proto.pulse_max_us, "frame_us": proto.frame_us},
        "safety": {"flat_tolerance": _tenths(proto.flat_tolerance_mm, "flat_tolerance_mm"),
                   "slew_rate": _tenths(proto.slew_mm_s, "slew_mm_s"),
                   "safe_height": _tenths(proto.safe_height_mm, "safe_height_mm")},
    }


@lru_cache(maxsize=4)
def load_spec(path: str | Path = SPEC_PATH, prototype: str | Path = PROTOTYPE_PATH) -> Spec:
    """Read and validate the specification merged with the prototype definition; raises
    ValueError on an inconsistent file (PrototypeError for the prototype file)."""
    data = Path(path).read_bytes()
    raw = tomllib.loads(data.decode())
    proto = load_prototype(prototype)
    if proto.resolution_mm != 0.1:
        raise ValueError(f"{prototype}: motion.resolution_mm must be 0.1, the wire's unit")
    for table, entries in prototype_tables(proto).items():
        clash = set(raw.get(table, {})) & set(entries)
        if clash:
            raise ValueError(f"{path}: [{table}] {sorted(clash)} belong to {prototype} (one definition)")
        raw.setdefault(table, {}).update(entries)
    surf = raw["surface"]
    cells = tuple(tuple(c) for c in surf["present_cells"])
    actuators = tuple(tuple(a) for a in surf["actuators"])
    corners = tuple(tuple(actuators.index(node) for node in _corners(c)) for c in cells)
    templates = {}
    for m in raw["message"]:
        fields = []
        for f in m["fields"]:
            if f[1] not in _CTYPES:
                raise ValueError(f"{m['name']}.{f[0]}: type {f[1]!r} is not one of {sorted(_CTYPES)}")
            if isinstance(f[2], str) and f[2] not in LAYOUT_COUNTS:
                raise ValueError(f"{m['name']}.{f[0]}: count {f[2]!r} is not an int or one of {LAYOUT_COUNTS}")
            fields.append(FieldSpec(f[0], f[1], f[2] if isinstance(f[2], str) else int(f[2])))
        templates[m["name"]] = MessageSpec(m["name"], int(m["id"]), m["dir"], tuple(fields), m.get("reply"))
    law = raw["law"]
    if templates["START_LAW"].fields[-1].count != len(law["params"]):
        raise ValueError(f"START_LAW.param has {templates['START_LAW'].fields[-1].count} values, "
                         f"[law] params names {len(law['params'])}")
    counts = {"block": min(int(law["default_objects"]), int(law["block_max"])), "nodes": len(actuators)}
    messages = {k: m.resolve(counts) for k, m in templates.items()}
    ids = [m.id for m in messages.values()]
    if len(set(ids)) != len(ids):
        raise ValueError("duplicate message ids")
    for m in messages.values():
        if (m.dir == "to_board") != (m.id < 0x80):
            raise ValueError(f"{m.name}: ids below 0x80 go to the board, from 0x80 to the host")
    reject = dict(sorted(raw["reject"].items(), key=lambda kv: kv[1]))
    if list(reject.values()) != list(range(1, len(reject) + 1)):
        raise ValueError("reject codes must be 1..N")
    counted = next(f.count for f in templates["STATUS"].fields if f.name == "rejected")
    if counted != len(reject):
        raise ValueError(f"STATUS.rejected counts {counted} reasons, [reject] has {len(reject)}")
    canonical = json.dumps(raw, sort_keys=True, separators=(",", ":")).encode()
    spec_hash = int.from_bytes(hashlib.sha256(canonical).digest()[:4], "little")
    return Spec(raw, messages, reject, actuators, cells, corners, spec_hash, templates, counts)


def generate_header(spec: Spec | None = None) -> str:
    """C header text for the firmware, generated from the specification."""
    s = spec or load_spec()
    p, fw, act, saf = s["protocol"], s["firmware"], s["actuator"], s["safety"]
    out = [
        "/* Generated by hardware/spec.py from hardware/protocol_spec.toml. Do not edit. */",
        "#pragma once",
        "#include <stdint.h>",
        "#ifdef __cplusplus",
        "#define MS_STATIC_ASSERT static_assert",
        "#else",
        "#define MS_STATIC_ASSERT _Static_assert",
        "#endif",
        "",
        f"#define MS_SPEC_HASH 0x{s.hash:08X}UL",
        f"#define MS_PROTOCOL_VERSION {p['version']}",
        f"#define MS_BAUDRATE {p['baudrate']}UL",
        f"#define MS_CRC_INIT 0x{p['crc_init']:04X}",
        f"#define MS_HEADER_SIZE {p['header_size']}",
        f"#define MS_CRC_SIZE {p['crc_size']}",
        f"#define MS_MIN_ENCODED_TO_BOARD {p['max_encoded_to_board']}",
        f"#define MS_FW_MAJOR {fw['version_major']}",
        f"#define MS_FW_MINOR {fw['version_minor']}",
        f"#define MS_SERIAL_RX_BUFFER {fw['serial_rx_buffer']}",
        f"#define MS_SERIAL_TX_BUFFER {fw['serial_tx_buffer']}",
        f"#define MS_N_ACT {s.n_actuators}",
        f"#define MS_N_CELLS {len(s.cells)}",
        f"#define MS_STROKE {act['stroke']}",
        f"#define MS_ACT_SPEED {act['speed']}",
        f"#define MS_PULSE_MIN_US {act['pulse_min_us']}",
        f"#define MS_PULSE_MAX_US {act['pulse_max_us']}",
        f"#define MS_FRAME_US {act['frame_us']}UL",
        f"#define MS_FLAT_TOL {saf['flat_tolerance']}",
        f"#define MS_SLEW_RATE {saf['slew_rate']}",
        f"#define MS_WATCHDOG_MS {saf['watchdog_ms']}",
        f"#define MS_SAFE_HEIGHT {saf['safe_height']}",
        "",
    ]
    for name, code in s.reject.items():
        out.append(f"#define MS_REJ_{name} {code}")
    out.append(f"#define MS_N_REJECT {len(s.reject)}")
    for name, bit in s["flags"].items():
        out.append(f"#define MS_FLAG_{name} 0x{bit:02X}")
    out.append("")
    law = s["law"]
    out.append("/* Law mode. */")
    for key in ("block_max", "hold_after_ms", "level_after_ms", "min_period_ms", "max_period_ms"):
        out.append(f"#define MS_LAW_{key.upper()} {law[key]}")
    for table, prefix in (("laws", "MS_LAWCODE_"), ("modes", "MS_MODE_"), ("detail", "MS_LAWREJ_")):
        for name, code in law[table].items():
            out.append(f"#define {prefix}{name.upper()} {code}")
    for name, bit in law["flags"].items():
        out.append(f"#define MS_LAWFLAG_{name} 0x{bit:02X}")
    out.append(f"#define MS_N_LAW_PARAMS {len(law['params'])}")
    out.append("/* START_LAW.param index of each parameter: MS_P_<name>. */")
    out.append("enum { " + ", ".join(f"MS_P_{n} = {k}" for k, n in enumerate(law["params"])) + " };")
    out.append("")
    pins = s["surface"]["pins"]
    out.append("/* Arduino pin of each actuator, in the spec's actuator order. */")
    out.append("static const uint8_t MS_PINS[MS_N_ACT] = {" + ", ".join(map(str, pins)) + "};")
    out.append("/* Actuator index of each cell's corners Z1, Z2, Z3, Z4 (flat: Z1 - Z2 + Z3 - Z4 = 0). */")
    rows = ", ".join("{" + ", ".join(map(str, c)) + "}" for c in s.cell_corners)
    out.append(f"static const uint8_t MS_CELL_CORNERS[MS_N_CELLS][4] = {{{rows}}};")
    out.append("")
    for m in s.messages.values():
        out.append(f"#define MS_MSG_{m.name} 0x{m.id:02X}")
        if not s.templates[m.name].sized_by_layout:
            out.append(f"#define MS_SIZE_{m.name} {m.size}")
        body = " ".join(
            f"{_CTYPES[f.type][0]} {f.name}" + (f"[{f.count}];" if f.count > 1 else ";") for f in m.fields
        )
        cname = "ms_" + m.name.lower() + "_t"
        if m.name in s.templates and s.templates[m.name].sized_by_layout:
            out.append(f"/* {m.name}: sized by the law layout, typedef in law_gen.h */")
            continue
        if m.fields:
            out.append(f"typedef struct __attribute__((packed)) {{ {body} }} {cname};")
            out.append(f"MS_STATIC_ASSERT(sizeof({cname}) == {m.size}, \"{m.name} size\");")
    out.append("")
    return "\n".join(out)


def markdown_tables(spec: Spec | None = None) -> str:
    """The message, rejection and actuator tables of hardware/README.md, from the spec."""
    s = spec or load_spec()
    out = ["| id | message | direction | reply | payload (little-endian) | bytes |",
           "|---|---|---|---|---|---|"]
    for m in s.templates.values():
        fields = ", ".join(f"{f.name}: {f.type}" + (f"[{f.count}]" if f.count != 1 else "") for f in m.fields)
        arrow = "PC → board" if m.dir == "to_board" else "board → PC"
        fixed = sum(f.size for f in m.fields if not isinstance(f.count, str))
        per = {}
        for f in m.fields:
            if isinstance(f.count, str):
                per[f.count] = per.get(f.count, 0) + _CTYPES[f.type][2]
        size = " + ".join([str(fixed)] + [f"{k}·{c}" for c, k in per.items()])
        out.append(f"| 0x{m.id:02X} | {m.name} | {arrow} | {m.reply or ''} | {fields or '—'} | {size} |")
    out += ["", "| code | rejection |", "|---|---|"]
    out += [f"| {code} | {name} |" for name, code in s.reject.items()]
    out += ["", "| index | node (Ia, Ja) | Uno pin |", "|---|---|---|"]
    out += [f"| {k} | ({a[0]}, {a[1]}) | D{p} |" for k, (a, p) in enumerate(zip(s.actuators, s["surface"]["pins"]))]
    out += ["", "| cell (I, J) | corners Z1, Z2, Z3, Z4 (actuator index) |", "|---|---|"]
    out += [f"| C({c[0]},{c[1]}) | {', '.join(map(str, z))} |" for c, z in zip(s.cells, s.cell_corners)]
    return "\n".join(out) + "\n"


if __name__ == "__main__":  # python -m hardware.spec [--markdown] > protocol_gen.h
    import sys

    print(markdown_tables() if "--markdown" in sys.argv else generate_header(), end="")
