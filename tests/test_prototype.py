"""The one definition of the prototype T (hardware/prototype.toml): its layout against a
hand-written T, the readers that take it (protocol spec, scenario), and the z_cmd <-> channel
conversion, also for a wiring whose channels do not follow the node order."""
from __future__ import annotations

import tomllib

import numpy as np
import pytest

from fmus.common.geometry import Grid
from hardware.prototype import PROTOTYPE_PATH, PrototypeError, load_prototype
from hardware.spec import load_spec
from orchestrator.scenarios.schema import SCENARIO_DIR, ScenarioError, load, validate

# The T written out by hand: three cells in a row on top (J = 2), one below the middle.
T_CELLS_ROW_MAJOR = [(2, 1), (1, 2), (2, 2), (3, 2)]
T_NODES_ROW_MAJOR = [(2, 1), (3, 1), (1, 2), (2, 2), (3, 2), (4, 2), (1, 3), (2, 3), (3, 3), (4, 3)]


def test_prototype_is_the_t():
    p = load_prototype()
    assert (p.n, p.m, p.W_mm, p.L_mm, p.stroke_mm) == (3, 2, 250.0, 250.0, 100.0)
    assert list(p.cells) == T_CELLS_ROW_MAJOR and list(p.nodes) == T_NODES_ROW_MAJOR
    assert list(p.pins) == list(range(2, 12))
    # C(1,2): Z1 = (1,2), Z2 = (2,2), Z3 = (2,3), Z4 = (1,3) -> channels 2, 3, 7, 6
    assert p.cell_corners[1] == (2, 3, 7, 6)
    assert p.exits == ({"I": 2, "J": 1, "side": "W", "lo": 0.0, "hi": 1.0},)
    assert (p.slew_mm_s, p.update_period_s, p.resolution_mm) == (20.0, 0.02, 0.1)


def test_protocol_spec_and_scenario_read_the_same_definition():
    p, s = load_prototype(), load_spec()
    assert s.cells == p.cells and s.actuators == p.nodes and tuple(s["surface"]["pins"]) == p.pins
    assert s["actuator"]["stroke"] == 1000 and s["safety"]["slew_rate"] == 200   # 0.1 mm units
    assert s["safety"]["safe_height"] == 500 and s["safety"]["flat_tolerance"] == 10
    sc = load("prototype_t")                     # length unit mm
    g = sc.grid()
    assert (g.n, g.m, g.W, g.L) == (3, 2, 250.0, 250.0) and np.array_equal(g.mask, p.mask)
    assert g.cells == T_CELLS_ROW_MAJOR and g.nodes == T_NODES_ROW_MAJOR
    assert sc["surface.stroke"] == 100.0
    assert sc["surface.exits"] == [{"I": 2, "J": 1, "side": "W", "lo": 0.0, "hi": 1.0}]
    # in metres the same prototype scales, the layout does not change
    raw = tomllib.loads(SCENARIO_DIR.joinpath("prototype_t.toml").read_text())
    raw["length_unit"] = "m"
    raw["objects"].update(x0=[0.06], y0=[0.44], g=9.81, radius=0.02)  # every length in m
    raw["actuators"]["z_start"] = 0.05
    m = validate(raw)
    assert (m["surface.W"], m["surface.L"], m["surface.stroke"]) == (0.25, 0.25, 0.1)


def test_a_scenario_field_that_contradicts_the_prototype_is_refused():
    with pytest.raises(ScenarioError, match=r"surface.W = 300.0 contradicts surface.prototype"):
        load("prototype_t").with_overrides({"surface.W": 300.0})
    with pytest.raises(ScenarioError, match=r"surface.prototype = 'nowhere.toml': no such file"):
        load("prototype_t").with_overrides({"surface.prototype": "nowhere.toml"})
    # the same value as the prototype's is not a contradiction
    assert load("prototype_t").with_overrides({"surface.L": 250})["surface.L"] == 250.0


def test_z_cmd_to_channels_and_back_with_the_default_wiring():
    p = load_prototype()
    z_m = np.linspace(0.01, 0.1, 10)                      # FMU node order, metres
    h = p.to_channels(z_m, "m")
    np.testing.assert_allclose(h, z_m * 1000.0, rtol=1e-15)   # channel order = node order here
    np.testing.assert_allclose(p.from_channels(h, "m"), z_m, rtol=1e-15)
    assert p.channel_names("z_cmd")[:2] == ["z_cmd[2,1]", "z_cmd[3,1]"]
    with pytest.raises(PrototypeError, match="need 10 heights"):
        p.to_channels(np.zeros(9))


def test_a_permuted_wiring_maps_each_node_to_its_channel(tmp_path):
    """Channels wired in another order: the height of node (Ia, Ja) goes to that node's channel."""
    wiring = T_NODES_ROW_MAJOR[::-1]
    wiring[0], wiring[4] = wiring[4], wiring[0]
    text = PROTOTYPE_PATH.read_text()
    start = text.index("nodes = [")
    end = text.index("]]", start) + 2
    path = tmp_path / "prototype.toml"
    path.write_text(text[:start] + "nodes = " + str([list(n) for n in wiring]) + text[end:])
    p = load_prototype(path)
    assert list(p.nodes) == wiring
    grid_nodes = Grid(3, 2, mask=p.mask).nodes
    z_cm = {node: 1.0 + 0.5 * k for k, node in enumerate(grid_nodes)}   # cm, keyed by node
    z = np.array([z_cm[node] for node in grid_nodes])
    h = p.to_channels(z, "cm")
    assert h.tolist() == [10.0 * z_cm[node] for node in wiring]          # hand-mapped
    np.testing.assert_array_equal(p.from_channels(h, "cm"), z)
    assert p.channel((2, 1)) == wiring.index((2, 1))
    # the corners follow the channels: cell C(2,1) is Z1..Z4 = (2,1), (3,1), (3,2), (2,2)
    assert p.cell_corners[0] == tuple(wiring.index(n) for n in [(2, 1), (3, 1), (3, 2), (2, 2)])


@pytest.mark.parametrize("old, new, fragment", [
    ("[1, 3], [2, 3], [3, 3], [4, 3]]", "[1, 3], [2, 3], [3, 3], [1, 1]]", "not exactly the present nodes"),
    ("pins = [2, 3, 4, 5, 6, 7, 8, 9, 10, 11]", "pins = [2, 3, 4, 5, 6, 7, 8, 9, 10, 10]", "distinct pin"),
    ("[false, true, false]]", "[false, true]]", "surface.mask must be 2 rows of 3"),
    ('side = "W"', 'side = "Q"', "surface.exits"),
    ("slew_mm_s = 20.0", "slew_mm_s = -20.0", "slew_mm_s = -20.0"),
])
def test_an_inconsistent_prototype_file_names_the_field(tmp_path, old, new, fragment):
    text = PROTOTYPE_PATH.read_text()
    assert old in text
    path = tmp_path / "prototype.toml"
    path.write_text(text.replace(old, new))
    with pytest.raises(PrototypeError, match=fragment):
        load_prototype(path)
