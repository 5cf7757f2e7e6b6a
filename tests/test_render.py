"""Tests of the scenario renderer on a hand-built 4-way junction."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import shapely
from matplotlib.colors import to_rgb

from sah_cli.geometry import box_corners, offset_polyline, resample_polyline
from sah_cli.map.model import Lane, LightProgram, RoadMap, Roadblock
from sah_cli.scenario import render
from sah_cli.scenario.birdseye import render_many, render_scenario, scenario_figure
from sah_cli.scenario.render import EGO
from sah_cli.scenario.scenario import DT, HISTORY_STEPS, AgentTracks, Scenario
from sah_cli.types import EGO_STATE_DIM, AgentType, Behavior, LightState, SahError, StateIdx, TurnKind

HALF_W = 1.75  # half lane width [m]
INNER, OUTER = 10.0, 80.0  # arm extent from the junction centre [m]


# ------------------------------------------------------------------ synthetic map
def _rot(k: int) -> np.ndarray:
    a = k * np.pi / 2.0
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _lane(lid: int, xy: np.ndarray, rb: int, **kw) -> Lane:
    xy = resample_polyline(np.asarray(xy, dtype=float), 0.5)
    return Lane(id=lid, centerline=xy, left_boundary=offset_polyline(xy, HALF_W),
                right_boundary=offset_polyline(xy, -HALF_W), width=2 * HALF_W, speed_limit=15.0,
                roadblock=rb, **kw)


def _bezier(p0, c, p1, n: int = 40) -> np.ndarray:
    u = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - u) ** 2 * np.asarray(p0) + 2 * (1 - u) * u * np.asarray(c) + u**2 * np.asarray(p1)


def build_junction(offset=(0.0, 0.0), base_id: int = 0, junction: int = 0):
    """A 4-way junction: per arm an inbound and an outbound straight lane, plus straight/left/right
    connectors with three light groups. Arm k is the west arm rotated by k * 90 deg (W, S, E, N).

    Returns (lanes, roadblocks, intersection, crosswalk, program, ids) where ids maps
    ("in"|"out", k) and ("conn", k_from, kind) to lane ids.
    """
    off = np.asarray(offset, dtype=float)
    lanes, rbs, ids = {}, {}, {}
    nid = base_id

    def new_id():
        nonlocal nid
        nid += 1
        return nid

    for k in range(4):
        r = _rot(k)
        inbound = np.array([[-OUTER, -HALF_W], [-INNER, -HALF_W]]) @ r.T + off
        outbound = np.array([[-INNER, HALF_W], [-OUTER, HALF_W]]) @ r.T + off
        for kind, xy in (("in", inbound), ("out", outbound)):
            lid = new_id()
            rbs[lid] = Roadblock(lid, (lid,))
            ids[(kind, k)] = lid
            lanes[lid] = xy
    groups = {0: 1, 2: 1, 1: 2, 3: 2}  # straight + right: EW = 1, NS = 2; left turns EW = 3, NS = 4
    conns = {}
    for k in range(4):
        r = _rot(k)
        p0 = np.array([-INNER, -HALF_W]) @ r.T + off
        specs = {
            TurnKind.STRAIGHT: ((k + 2) % 4, np.array([[-INNER, -HALF_W], [INNER, -HALF_W]]) @ r.T + off),
            TurnKind.LEFT: ((k + 3) % 4, _bezier([-INNER, -HALF_W], [HALF_W, -HALF_W], [HALF_W, INNER]) @ r.T
                            + off),
            TurnKind.RIGHT: ((k + 1) % 4, _bezier([-INNER, -HALF_W], [-HALF_W, -HALF_W], [-HALF_W, -INNER])
                             @ r.T + off),
        }
        for turn, (k_to, xy) in specs.items():
            assert np.allclose(xy[0], p0)
            lid = new_id()
            group = groups[k] + (2 if turn == TurnKind.LEFT else 0)
            conns[lid] = (xy, ids[("in", k)], ids[("out", k_to)], turn, group)
            ids[("conn", k, turn)] = lid
            rbs[lid] = Roadblock(lid, (lid,), is_connector=True, intersection=junction)
    succ = {lid: [] for lid in lanes}
    pred = {lid: [] for lid in lanes}
    for lid, (_, a, b, _, _) in conns.items():
        succ[a].append(lid)
        pred[b].append(lid)
    out = {}
    for lid, xy in lanes.items():
        out[lid] = _lane(lid, xy, lid, successors=tuple(succ[lid]), predecessors=tuple(pred[lid]))
    for lid, (xy, a, b, turn, group) in conns.items():
        out[lid] = _lane(lid, xy, lid, predecessors=(a,), successors=(b,), is_connector=True, turn=turn,
                         light_group=group, intersection=junction)
    inter = shapely.box(off[0] - INNER, off[1] - INNER, off[0] + INNER, off[1] + INNER)
    cw = shapely.box(off[0] + INNER + 1.0, off[1] - 2 * HALF_W, off[0] + INNER + 4.0, off[1] + 2 * HALF_W)
    prog = LightProgram(junction=junction, phases=((1,), (3,), (2,), (4,)), green_s=(8.0, 4.0, 8.0, 4.0),
                        offset_s=6.5)  # EW straight turns yellow at t = 1.5 s
    return out, rbs, inter, cw, prog, ids


def make_map() -> tuple[RoadMap, dict]:
    lanes, rbs, inter, cw, prog, ids = build_junction()
    carpark = shapely.box(20.0, -40.0, 45.0, -15.0)
    rmap = RoadMap(name="test/junction", lanes=lanes, roadblocks=rbs, intersections={0: inter},
                   crosswalks=(cw,), carparks=(carpark,), light_programs={0: prog})
    return rmap, ids


# ------------------------------------------------------------------ synthetic scenario
DURATION = 3.0
T = HISTORY_STEPS + int(round(DURATION / DT)) + 1  # 51


def make_scenario() -> Scenario:
    rmap, ids = make_map()
    t = (np.arange(T) - HISTORY_STEPS) * DT
    ego = np.zeros((T, EGO_STATE_DIM))
    speed = 12.0
    ego[:, StateIdx.X] = -25.0 + speed * t
    ego[:, StateIdx.Y] = -HALF_W
    ego[:, StateIdx.VX] = speed

    specs = [
        # type, behaviour, size (l, w, h), x, y at t = 0 (or when it appears), yaw, vx, vy, valid from
        (AgentType.VEHICLE, Behavior.DEFAULT, (4.8, 2.0, 1.6), -5.0, -HALF_W, 0.0, 11.0, 0.0, 0),
        (AgentType.VEHICLE, Behavior.DEFAULT, (4.6, 1.9, 1.5), 45.0, HALF_W, np.pi, -9.0, 0.0, 0),
        (AgentType.VEHICLE, Behavior.STOPPED, (5.0, 2.0, 1.7), HALF_W, 25.0, -np.pi / 2, 0.0, 0.0, 0),
        (AgentType.VEHICLE, Behavior.DEFAULT, (4.5, 1.9, 1.5), -HALF_W, -16.0, np.pi / 2, 0.0, 0.0, 0),
        (AgentType.PEDESTRIAN, Behavior.DEFAULT, (0.7, 0.7, 1.8), 12.5, 4.5, -np.pi / 2, 0.0, -1.3, 0),
        (AgentType.PEDESTRIAN, Behavior.DEFAULT, (0.7, 0.7, 1.8), 13.5, -5.0, np.pi / 2, 0.0, 1.4, 35),
        (AgentType.BICYCLE, Behavior.DEFAULT, (1.8, 0.6, 1.6), -45.0, HALF_W + 1.0, np.pi, -4.0, 0.0, 0),
        (AgentType.TRAFFIC_CONE, Behavior.STOPPED, (0.4, 0.4, 0.7), -12.0, 4.2, 0.0, 0.0, 0.0, 0),
        (AgentType.BARRIER, Behavior.STOPPED, (2.0, 0.5, 1.0), -16.0, 4.2, 0.0, 0.0, 0.0, 0),
    ]
    n = len(specs)
    states = np.zeros((n, T, 5))
    valid = np.zeros((n, T), bool)
    for i, (_, _, _, x0, y0, yaw, vx, vy, v0) in enumerate(specs):
        tt = t - max(t[v0], 0.0)
        states[i, :, 0] = x0 + vx * tt
        states[i, :, 1] = y0 + vy * tt
        states[i, :, 2] = yaw
        states[i, :, 3] = vx
        states[i, :, 4] = vy
        valid[i, v0:] = True
    agents = AgentTracks(
        ids=np.arange(n) + 100, types=np.array([s[0] for s in specs]),
        size=np.array([s[2] for s in specs]), states=states, valid=valid,
        behavior=np.array([s[1] for s in specs]), lanes=tuple(() for _ in specs),
        trigger_distance=np.full(n, np.nan), ped_path=np.full((n, 4), np.nan), cross_time=np.full(n, np.nan),
    )
    groups = np.array(rmap.light_groups)
    light_states = rmap.light_states(t)
    goal_lane = ids[("out", 2)]
    return Scenario(
        id="test/starting_straight_traffic_light_intersection_traversal/0",
        type="starting_straight_traffic_light_intersection_traversal", town="boston", seed=0,
        duration_s=DURATION, map=rmap, ego=ego, agents=agents, light_groups=groups,
        light_states=light_states,
        route=(ids[("in", 0)], ids[("conn", 0, TurnKind.STRAIGHT)], goal_lane),
        goal=np.array([ego[-1, 0] + 8.0, -HALF_W, 0.0]), goal_lanes=(goal_lane,),
        expert_reference=ego[HISTORY_STEPS:, :3], obstacle_points=np.array([[-12.0, 4.2], [-16.0, 4.2]]),
    )


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return make_scenario()


# ------------------------------------------------------------------ image helpers
def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG signature"
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13
    w, h = struct.unpack(">II", data[16:24])
    crc = struct.unpack(">I", data[29:33])[0]
    assert crc == zlib.crc32(data[12:29]) & 0xFFFFFFFF, "corrupt IHDR"
    assert data[-8:-4] == b"IEND"
    return w, h


def _read_rgb(path: Path) -> np.ndarray:
    from matplotlib.image import imread

    img = imread(path)
    return img[..., :3].astype(np.float64)


def _colour_mask(img: np.ndarray, colour: str, tol: float = 0.08) -> np.ndarray:
    return np.abs(img - np.asarray(to_rgb(colour))).max(-1) < tol


def _to_pixels(fig, xy: np.ndarray) -> np.ndarray:
    """Data coordinates -> (row, col) image indices of the saved figure."""
    ax = fig.axes[0]
    px = ax.transData.transform(np.atleast_2d(xy))
    height = fig.canvas.get_width_height()[1]
    return np.stack([height - px[:, 1], px[:, 0]], -1)


# ------------------------------------------------------------------ tests
def test_render_writes_png_of_expected_size(scenario, tmp_path):
    out = render_scenario(scenario, tmp_path / "nested" / "deeper" / "sc.png")
    assert out == tmp_path / "nested" / "deeper" / "sc.png"
    assert out.is_file()
    w, h = _png_size(out)
    assert (w, h) == (int(render.FIGSIZE[0] * render.DPI), int(render.FIGSIZE[1] * render.DPI))
    img = _read_rgb(out)
    assert img.shape[:2] == (h, w)
    # not blank: plenty of contrast and many distinct colours
    assert img.std() > 0.08
    assert len(np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 200


def test_ego_box_pixels_have_ego_colour(scenario, tmp_path):
    fig = scenario_figure(scenario)
    path = tmp_path / "ego.png"
    fig.savefig(path, dpi=render.DPI)
    img = _read_rgb(path)
    # sample a grid inside the ego box at t = 0, away from the heading tick and the edge
    x, y, yaw = scenario.ego[scenario.start_index, :3]
    cx = x + render.EGO_REAR_AXLE_TO_CENTER * np.cos(yaw)
    lon, lat = np.meshgrid(np.linspace(-2.0, -0.4, 5), np.linspace(-0.8, 0.8, 5))
    pts = np.stack([cx + lon.ravel(), y + lat.ravel()], -1)
    pts = pts[np.abs(lat.ravel()) > 0.35]  # skip the tick along the axis
    rc = np.round(_to_pixels(fig, pts)).astype(int)
    hits = _colour_mask(img, EGO)[rc[:, 0], rc[:, 1]]
    assert hits.mean() > 0.8, f"only {hits.mean():.0%} of ego-box samples are ego-coloured"
    # and the ego colour is concentrated near the ego, not everywhere
    total = _colour_mask(img, EGO).sum()
    assert 30 < total < 0.05 * img.shape[0] * img.shape[1]
    # far from the ego (a corner of the view) there is no ego colour
    corner = np.round(_to_pixels(fig, np.array([[x - 60.0, y + 60.0]]))).astype(int)[0]
    patch = _colour_mask(img, EGO)[corner[0] - 5:corner[0] + 5, corner[1] - 5:corner[1] + 5]
    assert not patch.any()


def test_agents_lights_and_markers_are_drawn(scenario, tmp_path):
    fig = scenario_figure(scenario)
    path = tmp_path / "agents.png"
    fig.savefig(path, dpi=render.DPI)
    img = _read_rgb(path)
    # the lead vehicle's box centre is vehicle orange
    lead = scenario.agents.states[0, scenario.start_index, :2]
    r, c = np.round(_to_pixels(fig, lead)).astype(int)[0]
    assert _colour_mask(img, render.AGENT_COLOURS[AgentType.VEHICLE])[r - 1:r + 2, c - 1:c + 2].any()
    # each light colour of the junction's state at t = 0 appears somewhere
    for state in set(scenario.light_state_at(scenario.start_index).values()):
        assert _colour_mask(img, render.LIGHT_COLOURS[LightState(state)], tol=0.06).sum() > 10
    # obstacle crosses (red) and the goal star (gold)
    assert _colour_mask(img, render.OBSTACLE, tol=0.1).sum() > 20
    assert _colour_mask(img, render.GOAL, tol=0.08).sum() > 20
    # the legend names what is in the scene
    labels = {t.get_text() for t in fig.legends[0].get_texts()}
    assert {"vehicle", "pedestrian", "cone", "goal", "stopped vehicle", "appears later"} <= labels


def _light_dots(fig) -> tuple[np.ndarray, list[tuple]]:
    ax = fig.axes[0]
    colls = [c for c in ax.collections if c.get_zorder() == render.Z_LIGHTS]
    assert len(colls) == 1
    return colls[0].get_offsets(), [tuple(np.round(fc[:3], 3)) for fc in colls[0].get_facecolors()]


def _colour_key(state: int) -> tuple:
    return tuple(np.round(to_rgb(render.LIGHT_COLOURS[LightState(state)]), 3))


def test_traffic_light_dots_follow_step(scenario):
    start = scenario.start_index
    states = scenario.light_states
    changed = [k for k in range(scenario.num_steps) if not np.array_equal(states[k], states[start])]
    assert changed, "the synthetic light program must change state within the log"
    signalled = [ln for ln in scenario.map.lanes.values() if ln.light_group is not None]
    starts = {tuple(np.round(ln.centerline[0], 1)) for ln in signalled}
    for step in (start, changed[0]):
        by_group = scenario.light_state_at(step)
        offsets, cols = _light_dots(scenario_figure(scenario, step=step))
        # one dot per approach, or one per movement where the movements of an approach differ
        assert len(starts) <= len(offsets) <= len(signalled)
        assert set(cols) == {_colour_key(by_group[ln.light_group]) for ln in signalled}
        # every dot sits at (or within a lane width of) a connector start
        d = np.linalg.norm(offsets[:, None, :] - np.array(sorted(starts))[None], axis=-1).min(1)
        assert (d < 2.0).all()
    # the ego's approach (west, k = 0) at t = 0: straight green, left-turn red -> two colours there
    west = np.array([-10.0, -HALF_W])
    offsets, cols = _light_dots(scenario_figure(scenario, step=start))
    near = np.linalg.norm(offsets - west, axis=1) < 2.0
    expect = {_colour_key(LightState.GREEN), _colour_key(LightState.RED)}
    assert {c for c, n in zip(cols, near) if n} == expect


def test_driven_and_collisions(scenario, tmp_path):
    base = _read_rgb(render_scenario(scenario, tmp_path / "base.png"))
    t = np.arange(31) * DT
    driven = np.stack([-25.0 + 9.0 * t, -HALF_W + 0.6 * np.sin(t), np.zeros_like(t)], -1)
    collisions = np.array([[-8.0, -HALF_W]])
    fig = scenario_figure(scenario, driven=driven, collisions=collisions)
    path = tmp_path / "run.png"
    fig.savefig(path, dpi=render.DPI)
    img = _read_rgb(path)
    driven_px = _colour_mask(img, render.DRIVEN, tol=0.1)
    assert driven_px.sum() > 100 and _colour_mask(base, render.DRIVEN, tol=0.1).sum() < 10
    # the driven path's midpoint pixel is close to a driven-coloured pixel
    r, c = np.round(_to_pixels(fig, driven[15, :2])).astype(int)[0]
    assert driven_px[r - 2:r + 3, c - 2:c + 3].any()
    # a big red ring around the collision point: red at ~ring radius, and red count grows
    red = _colour_mask(img, render.COLLISION, tol=0.12)
    assert red.sum() > _colour_mask(base, render.COLLISION, tol=0.12).sum() + 100
    r, c = np.round(_to_pixels(fig, collisions[0])).astype(int)[0]
    assert red[r - 14:r + 15, c - 14:c + 15].sum() > 40
    labels = {t.get_text() for t in fig.legends[0].get_texts()}
    assert {"driven (simulated)", "collision"} <= labels
    # xy-only driven paths work too
    out = render_scenario(scenario, tmp_path / "run_xy.png", driven=driven[:, :2], collisions=[])
    assert _png_size(out) == (800, 800)


@pytest.mark.parametrize("step", [-1, T, T + 100])
def test_bad_step_raises(scenario, tmp_path, step):
    with pytest.raises(SahError, match="out of range"):
        render_scenario(scenario, tmp_path / "bad.png", step=step)
    assert not (tmp_path / "bad.png").exists()


def test_bad_driven_raises(scenario, tmp_path):
    with pytest.raises(SahError, match="driven"):
        render_scenario(scenario, tmp_path / "bad.png", driven=np.zeros(5))


def test_later_step_moves_agents(scenario, tmp_path):
    last = scenario.num_steps - 1
    fig = scenario_figure(scenario, step=last)
    path = tmp_path / "last.png"
    fig.savefig(path, dpi=render.DPI)
    img = _read_rgb(path)
    # the ego box has moved to its final logged position
    x, y, yaw = scenario.ego[last, :3]
    centre = np.array([[x + render.EGO_REAR_AXLE_TO_CENTER - 1.2, y + 0.7]])
    r, c = np.round(_to_pixels(fig, centre)).astype(int)[0]
    assert _colour_mask(img, EGO)[r - 1:r + 2, c - 1:c + 2].all()
    # the late pedestrian (valid from step 35) is drawn at its position with the pedestrian colour
    ped = scenario.agents.states[5, last, :2]
    r, c = np.round(_to_pixels(fig, ped)).astype(int)[0]
    ped_px = _colour_mask(img, render.AGENT_COLOURS[AgentType.PEDESTRIAN], tol=0.12)
    assert ped_px[r - 2:r + 3, c - 2:c + 3].any()


def test_render_many_names_files(scenario, tmp_path):
    paths = render_many([scenario], tmp_path / "many")
    name = "test__starting_straight_traffic_light_intersection_traversal__0.png"
    assert paths == [tmp_path / "many" / name]
    assert paths[0].is_file() and _png_size(paths[0]) == (800, 800)


def test_render_with_logged_driven_path(scenario, tmp_path):
    # a [K, 3] driven path taken from the log renders (its speed is measured by `make bench`)
    out = render_scenario(scenario, tmp_path / "driven.png", driven=scenario.ego[20:, :3])
    assert out == tmp_path / "driven.png" and _png_size(out) == (800, 800)
    assert _colour_mask(_read_rgb(out), render.DRIVEN, tol=0.1).sum() > 20


def test_helper_geometry_is_consistent():
    # the box corners used for the ego match the Pacifica footprint
    c = box_corners(0.0, 0.0, 0.3, render.EGO_LENGTH, render.EGO_WIDTH)
    assert np.isclose(np.linalg.norm(c[0] - c[3]), render.EGO_LENGTH)
    assert np.isclose(np.linalg.norm(c[0] - c[1]), render.EGO_WIDTH)
    centre = render._ego_center(np.array([1.0, 2.0, np.pi / 2]))
    assert np.allclose(centre, [1.0, 2.0 + render.EGO_REAR_AXLE_TO_CENTER, np.pi / 2])
