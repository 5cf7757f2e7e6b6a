"""PDM stage 3: the drivable-area polygons near the ego and the ego-area flags of footprints.

PDM's drivable-area map (pdm_nuplan_facts.md A.6) holds the lane, lane-connector and car-park
polygons intersecting a square of half side ``map_radius`` around the ego centre. For every ego
footprint (4 corners + centre) the scorer needs which of these polygons contain which points
(A.11): MULTIPLE_LANES, NON_DRIVABLE_AREA and ONCOMING_TRAFFIC follow from that membership.

Deviation: a corner inside one of the map's intersection polygons (or AV2 drivable areas) counts
as drivable. Our lane connectors are lane-wide ribbons that do not tile a junction the way
nuPlan's scaled connector polygons do, so the outer front corner of any tight turn would leave
them. The intersections only enter the NON_DRIVABLE_AREA test, not the lane counts.

Speed: every polygon is cut once per map into chunks of ``CHUNK_QUADS`` boundary quads (prepared
shapely polygons with tight bounds; they tile the lane polygon). On top, a lazily filled raster of
``RASTER_RES`` cells caches, per map, the polygons that fully contain each cell (classified
exactly with shapely on the cell square the first time a point falls into it). A point in a
uniform cell gets the cell's polygons; a point in a cell crossed by a boundary is tested exactly
with one vectorised ``shapely.contains_xy`` against the nearby chunks. Membership is exact either
way, and a scenario's later calls reuse the cells of the earlier ones.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import shapely

from sah_cli.geometry import Array
from sah_cli.map.model import RoadMap

CHUNK_QUADS = 16  # boundary quads per chunk (8-16 m of lane)
GRID_CELL = 2.0  # [m] cell of the per-map point -> chunk table
GRID_MARGIN = 0.5  # [m] chunk bounds grown by this in the table (> half the raster cell diagonal)
RASTER_RES = 0.25  # [m] cell of the per-map membership cache

#: bit of the ego centre in the membership masks (corners are bits 0-3)
CENTRE_BIT = 4


class ChunkIndex:
    """The chunked polygons of one map: every lane / lane connector, then every car park.

    Attributes:
        keys: polygon keys, lane ids (>= 0) then car parks as ``-1 - k``.
        geoms: ``[C]`` prepared chunk polygons; owner: ``[C]`` polygon index of each chunk;
        bounds: ``[C, 4]`` chunk bounds; first/count: ``[P]`` chunk range of each polygon.
        origin, n_cell, cell_start, cell_chunks: a uniform grid (cell ``GRID_CELL``) over the map
            listing, per cell, the chunks whose bounds grown by ``GRID_MARGIN`` overlap it (CSR).
    """

    def __init__(self, road_map: RoadMap) -> None:
        rings, owner, keys = [], [], []
        for p, lid in enumerate(sorted(road_map.lanes)):
            lane = road_map.lanes[lid]
            keys.append(lid)
            left, right = lane.left_boundary, lane.right_boundary
            if len(left) == len(right) and shapely.Polygon(np.concatenate([left, right[::-1]])).is_valid:
                n_quads = len(left) - 1
                for i0 in range(0, n_quads, CHUNK_QUADS):
                    i1 = min(i0 + CHUNK_QUADS, n_quads)
                    ring = np.concatenate([left[i0:i1 + 1], right[i0:i1 + 1][::-1]])
                    rings.append(shapely.Polygon(ring))
                    owner.append(p)
            else:  # irregular lane: one chunk (its polygon as the map defines it)
                rings.append(lane.polygon)
                owner.append(p)
        for k, park in enumerate(road_map.carparks):
            keys.append(-1 - k)
            rings.append(park)
            owner.append(len(keys) - 1)
        geoms = np.array(rings, dtype=object)
        bad = ~shapely.is_valid(geoms)
        if bad.any():
            geoms[bad] = shapely.make_valid(geoms[bad])
        shapely.prepare(geoms)
        self.keys = np.array(keys, dtype=np.int64)
        self.key_index = {int(k): i for i, k in enumerate(self.keys)}
        self.geoms = geoms
        self.owner = np.array(owner, dtype=np.int64)
        self.bounds = shapely.bounds(geoms)
        self.first = np.searchsorted(self.owner, np.arange(len(keys)))
        self.count = np.bincount(self.owner, minlength=len(keys))
        self.carpark_bounds = shapely.bounds(np.array(road_map.carparks, dtype=object)).reshape(-1, 4)
        self._build_grid()
        self._build_raster()
        extra = [*road_map.intersections.values(), *road_map.extra_drivable]
        self.open_area = shapely.union_all(extra) if extra else None
        if self.open_area is not None:
            shapely.prepare(self.open_area)


    def _build_grid(self) -> None:
        lo = self.bounds[:, :2].min(axis=0) - GRID_MARGIN
        hi = self.bounds[:, 2:].max(axis=0) + GRID_MARGIN
        self.origin = lo
        self.n_cell = np.floor((hi - lo) / GRID_CELL).astype(np.int64) + 1
        b0 = np.floor((self.bounds[:, :2] - GRID_MARGIN - lo) / GRID_CELL).astype(np.int64)
        b1 = np.floor((self.bounds[:, 2:] + GRID_MARGIN - lo) / GRID_CELL).astype(np.int64)
        ny = b1[:, 1] - b0[:, 1] + 1
        counts = (b1[:, 0] - b0[:, 0] + 1) * ny
        chunk = np.repeat(np.arange(len(self.bounds)), counts)
        off = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        key = (b0[chunk, 0] + off // ny[chunk]) * self.n_cell[1] + b0[chunk, 1] + off % ny[chunk]
        order = np.argsort(key, kind="stable")
        per_cell = np.bincount(key, minlength=int(self.n_cell.prod()))
        self.cell_start = np.concatenate([[0], np.cumsum(per_cell)])
        self.cell_chunks = chunk[order]

    def _build_raster(self) -> None:
        lo = self.bounds[:, :2].min(axis=0) - 1.0
        hi = self.bounds[:, 2:].max(axis=0) + 1.0
        self.r_origin = lo
        self.r_shape = np.ceil((hi - lo) / RASTER_RES).astype(np.int64) + 1
        # 0: not classified yet, 1: crossed by a boundary, 2 + k: inside exactly the polygons of set k
        # (np.zeros maps pages lazily: only the cells near driven places take memory)
        self.codes = np.zeros(int(self.r_shape.prod()), dtype=np.uint32)
        self._set_id: dict[tuple[int, ...], int] = {(): 0}
        self._sets: list[tuple[int, ...]] = [()]
        self._index_sets()

    def _index_sets(self) -> None:
        """CSR arrays of the polygon sets (start, members, size, first member)."""
        sizes = np.array([len(m) for m in self._sets], dtype=np.int64)
        self._set_start = np.concatenate([[0], np.cumsum(sizes)])
        self._set_flat = np.array([m for key in self._sets for m in key], dtype=np.int64)
        self._set_size = sizes
        self._set_first = np.array([key[0] if key else -1 for key in self._sets], dtype=np.int64)

    def _classify(self, cells: np.ndarray) -> None:
        """Fill the raster codes of the (unique, flat) ``cells`` exactly."""
        i, j = cells // self.r_shape[1], cells % self.r_shape[1]
        x0 = self.r_origin[0] + i * RASTER_RES
        y0 = self.r_origin[1] + j * RASTER_RES
        pf, pc = self.candidates(np.column_stack([x0 + RASTER_RES / 2, y0 + RASTER_RES / 2]))
        b = self.bounds[pc]
        near = (b[:, 0] <= x0[pf] + RASTER_RES) & (b[:, 2] >= x0[pf]) & (b[:, 1] <= y0[pf] + RASTER_RES) & (
            b[:, 3] >= y0[pf])
        pf, pc = pf[near], pc[near]
        boxes = shapely.box(x0[pf], y0[pf], x0[pf] + RASTER_RES, y0[pf] + RASTER_RES)
        inside = shapely.contains(self.geoms[pc], boxes)
        touch = shapely.intersects(self.geoms[pc], boxes)
        mixed = np.bincount(pf, weights=(touch & ~inside).astype(np.float64), minlength=len(cells)) > 0
        codes = np.full(len(cells), 2, dtype=np.uint32)  # uniform and inside nothing (set 0)
        codes[mixed] = 1
        # uniform cells inside some polygons: one set per distinct owner tuple
        keep = inside & ~mixed[pf]
        cf, owner = pf[keep], self.owner[pc[keep]]
        if len(cf):
            # sorted by cell, then owner; a cell's key is its sorted distinct owners
            order = np.lexsort((owner, cf))
            cf, owner = cf[order], owner[order]
            dup = np.r_[False, (cf[1:] == cf[:-1]) & (owner[1:] == owner[:-1])]
            cf, owner = cf[~dup], owner[~dup]
            starts = np.flatnonzero(np.r_[True, cf[1:] != cf[:-1]])
            counts = np.diff(np.r_[starts, len(cf)])
            before = len(self._sets)
            single = counts == 1  # most cells lie inside one polygon: one lookup per distinct owner
            owners, inverse = np.unique(owner[starts[single]], return_inverse=True)
            sids = np.array([self._set_of((int(o),)) for o in owners], dtype=np.int64)
            codes[cf[starts[single]]] = 2 + sids[inverse]
            for s, c in zip(starts[~single], counts[~single]):
                codes[cf[s]] = 2 + self._set_of(tuple(int(m) for m in owner[s:s + c]))
            if len(self._sets) > before:
                self._index_sets()
        self.codes[cells] = codes

    def _set_of(self, key: tuple[int, ...]) -> int:
        """The id of polygon set ``key`` (sorted polygon indices), registered if new."""
        sid = self._set_id.get(key)
        if sid is None:
            sid = self._set_id[key] = len(self._sets)
            self._sets.append(key)
        return sid

    def point_polygons(self, points: Array) -> tuple[np.ndarray, np.ndarray]:
        """Every (point, polygon) containment of points ``[Q, 2]`` (polygon = index into ``keys``)."""
        inv = 1.0 / RASTER_RES
        ix = np.floor((points[:, 0] - self.r_origin[0]) * inv).astype(np.int64)
        iy = np.floor((points[:, 1] - self.r_origin[1]) * inv).astype(np.int64)
        nx, ny = int(self.r_shape[0]), int(self.r_shape[1])
        on_map = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        cell = np.where(on_map, ix * ny + iy, 0)
        code = np.where(on_map, self.codes[cell], 2)  # off the raster: inside nothing
        todo = code == 0
        if todo.any():
            self._classify(np.unique(cell[todo]))
            code = np.where(on_map, self.codes[cell], 2)
        # uniform cells: the cell's polygon set (most sets hold one polygon)
        sid = code.astype(np.int64) - 2
        size = self._set_size[np.maximum(sid, 0)]
        one = (sid >= 0) & (size == 1)
        qi = [np.flatnonzero(one)]
        poly = [self._set_first[sid[qi[0]]]]
        many = np.flatnonzero((sid >= 0) & (size > 1))
        if len(many):
            cnt = size[many]
            start = self._set_start[sid[many]]
            off = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            qi.append(np.repeat(many, cnt))
            poly.append(self._set_flat[np.repeat(start, cnt) + off])
        # cells crossed by a boundary: exact tests against the nearby chunks
        mq = np.flatnonzero(code == 1)
        if len(mq):
            pf, pc = self.candidates(points[mq])
            px, py = points[mq[pf], 0], points[mq[pf], 1]
            b = self.bounds[pc]
            near = (px >= b[:, 0]) & (px <= b[:, 2]) & (py >= b[:, 1]) & (py <= b[:, 3])
            pf, pc = pf[near], pc[near]
            hit = shapely.contains_xy(self.geoms[pc], px[near], py[near])
            pairs = np.unique(mq[pf[hit]] * len(self.keys) + self.owner[pc[hit]])
            qi.append(pairs // len(self.keys))
            poly.append(pairs % len(self.keys))
        return np.concatenate(qi), np.concatenate(poly)

    def candidates(self, centres: Array) -> tuple[np.ndarray, np.ndarray]:
        """(point, chunk) pairs whose grown chunk bounds share a grid cell with the point."""
        cell = np.floor((centres - self.origin) / GRID_CELL).astype(np.int64)
        inside = ((cell >= 0) & (cell < self.n_cell)).all(axis=1)
        key = np.where(inside, cell[:, 0] * self.n_cell[1] + cell[:, 1], 0)
        start = self.cell_start[key]
        cnt = np.where(inside, self.cell_start[key + 1] - start, 0)
        pf = np.repeat(np.arange(len(centres)), cnt)
        off = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        return pf, self.cell_chunks[np.repeat(start, cnt) + off]


_INDEX_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def chunk_index(road_map: RoadMap) -> ChunkIndex:
    """The (cached) chunk index of a map."""
    idx = _INDEX_CACHE.get(road_map)
    if idx is None:
        idx = ChunkIndex(road_map)
        _INDEX_CACHE[road_map] = idx
    return idx


@dataclass(frozen=True, eq=False)
class EgoAreas:
    """Ego-area flags ``[N, T]`` (PDM ``EgoAreaIndex``)."""

    multiple_lanes: np.ndarray
    non_drivable: np.ndarray
    oncoming: np.ndarray


@dataclass(frozen=True, eq=False)
class DrivableArea:
    """The drivable polygons near the ego (one call of the planner).

    Attributes:
        keys: ``[P]`` polygon keys (lane ids, car parks ``-1 - k``).
        on_route: ``[P]`` whether each polygon is a route lane.
        poly_local: ``[P_map]`` local index of every polygon of the map (-1: not local).
        index: the map's chunk index.
    """

    keys: np.ndarray
    on_route: np.ndarray
    poly_local: np.ndarray
    index: ChunkIndex

    @property
    def lane_ids(self) -> tuple[int, ...]:
        return tuple(int(k) for k in self.keys if k >= 0)

    def membership(self, corners: Array, centres: Array) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Which local polygon contains which footprint point.

        Args:
            corners: ``[F, 4, 2]`` footprint corners; centres: ``[F, 2]`` footprint centres.
        Returns:
            (footprint, polygon, point) index arrays of every containment; point 0-3 is a corner,
            4 (:data:`CENTRE_BIT`) the centre.
        """
        empty = np.zeros(0, dtype=np.int64)
        if len(centres) == 0 or len(self.keys) == 0:
            return empty, empty, empty
        pts = np.concatenate([corners, centres[:, None, :]], axis=1).reshape(-1, 2)
        q, poly = self.index.point_polygons(pts)
        local = self.poly_local[poly]
        keep = local >= 0
        q = q[keep]
        return q // 5, local[keep], q % 5

    def ego_areas(self, corners: Array, centres: Array) -> EgoAreas:
        """MULTIPLE_LANES, NON_DRIVABLE_AREA, ONCOMING_TRAFFIC of footprints ``[N, T, 4, 2]`` / ``[N, T, 2]``.

        - multiple lanes: more than one polygon holds a corner and no polygon holds all four;
        - non-drivable: some corner is in no polygon and not in a junction (or other open drivable
          area) of the map;
        - oncoming traffic: the centre is in no on-route polygon.
        """
        lead = centres.shape[:-1]
        n_f, n_p = int(np.prod(lead)), len(self.keys)
        f, p, c = self.membership(corners.reshape(-1, 4, 2), centres.reshape(-1, 2))
        corner = c < CENTRE_BIT
        fc, pcn, cc = f[corner], p[corner], c[corner]
        covered = np.zeros((n_f, 4), dtype=bool)
        covered[fc, cc] = True
        open_area = self.index.open_area
        if open_area is not None:  # junction (and other open drivable) areas hold corners too
            uf, uc = np.nonzero(~covered)
            if len(uf):
                pts = corners.reshape(-1, 4, 2)[uf, uc]
                covered[uf, uc] = shapely.contains_xy(open_area, pts[:, 0], pts[:, 1])
        # corners held by each (footprint, polygon) ((footprint, polygon, corner) is unique), flat
        held = np.bincount(fc * n_p + pcn, minlength=n_f * n_p)
        touched = np.bincount(np.flatnonzero(held) // n_p, minlength=n_f)
        single = np.zeros(n_f, dtype=bool)
        single[np.flatnonzero(held == 4) // n_p] = True
        multiple = (touched > 1) & ~single
        centre_on_route = np.zeros(n_f, dtype=bool)
        sel = ~corner
        centre_on_route[f[sel][self.on_route[p[sel]]]] = True
        return EgoAreas(multiple.reshape(lead), ~covered.all(axis=1).reshape(lead), (~centre_on_route).reshape(lead))


def local_drivable_area(road_map: RoadMap, centre: Array, radius: float, lanes_on_route: frozenset[int]
                        ) -> DrivableArea:
    """Lane, connector and car-park polygons intersecting the square ``centre +- radius``."""
    index = chunk_index(road_map)
    x, y = float(centre[0]), float(centre[1])
    box = shapely.box(x - radius, y - radius, x + radius, y + radius)
    lanes = road_map.lanes_in_box(x - radius, y - radius, x + radius, y + radius)
    lanes = [lid for lid, hit in zip(lanes, shapely.intersects(
        np.array([road_map.lanes[lid].polygon for lid in lanes], dtype=object), box)) if hit]
    parks = []
    if len(index.carpark_bounds):
        b = index.carpark_bounds
        near = np.flatnonzero((b[:, 0] <= x + radius) & (b[:, 2] >= x - radius)
                              & (b[:, 1] <= y + radius) & (b[:, 3] >= y - radius))
        parks = [int(-1 - k) for k in near if road_map.carparks[k].intersects(box)]
    keys = np.array([*lanes, *parks], dtype=np.int64)
    poly = np.array([index.key_index[int(k)] for k in keys], dtype=np.int64)
    local = np.full(len(index.keys), -1, dtype=np.int64)
    local[poly] = np.arange(len(keys))
    on_route = np.array([int(k) in lanes_on_route for k in keys], dtype=bool)
    return DrivableArea(keys=keys, on_route=on_route, poly_local=local, index=index)
