"""Initialisation of the joint solve: per-camera intrinsics, per-view board poses, and the
camera poses from a pose graph over shared board views.

The pose graph has one node per camera and an edge wherever two cameras saw the same board in
the same frame, weighted by the corners they share. A maximum spanning tree (most shared corners)
chains relative poses out from the reference camera, so rings where opposite cameras never share
a view still initialise; each edge's relative pose is a robust average over all shared frames.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree

from calibrate.bundle import BundleState, Observation
from rig.errors import StudioError
from rig.geometry.rotations import matrix_to_rodrigues, rodrigues_to_matrix


class CalibrationGraphError(StudioError):
    """The cameras do not form one connected graph over shared board views."""


def _T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rodrigues_to_matrix(np.asarray(rvec, dtype=np.float64).reshape(3))
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return T


def _rt(T: np.ndarray) -> np.ndarray:
    return np.concatenate([matrix_to_rodrigues(T[:3, :3]), T[:3, 3]])


def average_transforms(Ts: npt.ArrayLike, weights: np.ndarray | None = None) -> np.ndarray:
    """Robust average of rigid transforms: chordal L2 mean of rotations, then a second pass that
    drops members more than 3x the median rotation deviation; translation = weighted median-ish
    (mean of the inliers)."""
    Ts = np.asarray(Ts)
    w = np.ones(len(Ts)) if weights is None else np.asarray(weights, dtype=np.float64)
    keep = np.ones(len(Ts), dtype=bool)
    R = t = None
    for _ in range(2):
        M = np.einsum("n,nij->ij", w[keep], Ts[keep, :3, :3])
        U, _s, Vt = np.linalg.svd(M)
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        t = np.einsum("n,ni->i", w[keep], Ts[keep, :3, 3]) / w[keep].sum()
        ang = np.array([np.arccos(np.clip((np.trace(R.T @ Ti[:3, :3]) - 1) / 2, -1, 1)) for Ti in Ts])
        dev = np.linalg.norm(Ts[:, :3, 3] - t, axis=1)
        ang_thr = 3 * max(np.median(ang), 1e-4)
        dev_thr = 3 * max(np.median(dev), 1e-4)
        new_keep = (ang <= ang_thr) & (dev <= dev_thr)
        if new_keep.sum() < max(1, len(Ts) // 3) or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@dataclass
class InitResult:
    state: BundleState
    board_pose_ok: list[bool]
    """Per observation: its PnP pose was consistent and used."""
    tree_edges: list[tuple[int, int, int]]
    """(camera_a, camera_b, shared corners) of the spanning tree."""


def init_intrinsics(object_points: np.ndarray, observations: list[Observation], n_cameras: int,
                    image_sizes: list[tuple[int, int]], camera_names: list[str], n_dist: int = 5,
                    min_views: int = 4, given: dict[int, np.ndarray] | None = None) -> np.ndarray:
    """Per-camera ``cv2.calibrateCamera`` on that camera's views: (C, 4 + n_dist).
    ``given``: camera -> (4 + n_dist,) intrinsics known already (a lens calibrated from its own
    take, :mod:`calibrate.intrinsics`), used as they are."""
    intr = np.zeros((n_cameras, 4 + n_dist))
    by_cam: dict[int, list[Observation]] = defaultdict(list)
    for o in observations:
        by_cam[o.camera].append(o)
    for c in range(n_cameras):
        if given is not None and c in given:
            intr[c] = given[c]
            continue
        views = [o for o in by_cam[c] if len(o.point_ids) >= 6]
        if len(views) < min_views:
            raise StudioError(
                f"camera {camera_names[c]!r}: the board was found in only {len(views)} image(s) "
                f"with at least 6 corners; calibrating its lens needs at least {min_views}. "
                f"Add views of the board for this camera.")
        # use the views with the most corners first: calibrateCamera is O(views)
        views = sorted(views, key=lambda o: -len(o.point_ids))[:60]
        objp = [object_points[o.point_ids].astype(np.float32) for o in views]
        imgp = [o.uv.astype(np.float32).reshape(-1, 1, 2) for o in views]
        w, h = image_sizes[c]
        # OpenCV's own solution of the 5-coefficient model (its closed-form initialisation):
        # the joint solve refines it. A seed with k3 and tangential terms held at zero landed
        # in another, worse basin on weak data (4 nearly fronto-parallel views: fx 358 against
        # 456 at a higher cost); it is the fallback where the full model fails
        # (OpenCV's closed form needs views of varied tilt; with near-parallel ones the last
        # attempt starts from a guess: f = 0.9 x the image size, centred)
        f0 = 0.9 * max(w, h)
        K0 = np.array([[f0, 0, (w - 1) / 2], [0, f0, (h - 1) / 2], [0, 0, 1.0]])
        attempts = [(cv2.CALIB_FIX_K3 if n_dist == 4 else 0, None),
                    (cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST, None),
                    (cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
                     | cv2.CALIB_USE_INTRINSIC_GUESS, K0)]
        K = dist = None
        for flags, guess in attempts:
            try:
                _rms, K, dist, _r, _t = cv2.calibrateCamera(
                    objp, imgp, (w, h), None if guess is None else guess.copy(),
                    None if guess is None else np.zeros(5), flags=flags)
            except cv2.error:
                K = None
                continue
            if np.all(np.isfinite(K)) and np.all(np.isfinite(dist)) and K[0, 0] > 0:
                break
            K = None
        if K is None:
            raise StudioError(f"camera {camera_names[c]!r}: the intrinsics seed failed; check "
                              f"the board description and add varied board views")
        assert dist is not None  # solved with K
        d = np.zeros(n_dist)
        dist = dist.reshape(-1)
        d[: min(n_dist, dist.size)] = dist[: min(n_dist, dist.size)]
        intr[c] = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d]
    return intr


def board_poses_pnp(object_points: np.ndarray, observations: list[Observation],
                    intrinsics: np.ndarray) -> list[np.ndarray | None]:
    """Per observation the board -> camera transform (4, 4) by PnP, ``None`` where it fails."""
    out: list[np.ndarray | None] = []
    for o in observations:
        intr = intrinsics[o.camera]
        K = np.array([[intr[0], 0, intr[2]], [0, intr[1], intr[3]], [0, 0, 1.0]])
        X = object_points[o.point_ids]
        if len(X) < 4:
            out.append(None)
            continue
        # collinear corners (a single row at the image edge) fix no pose: IPPE returns NaN
        sv = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
        if sv[1] < 1e-3 * max(sv[0], 1e-12):
            out.append(None)
            continue
        planar = np.ptp(X[:, 2]) < 1e-9
        ok, rvec, tvec = cv2.solvePnP(X, o.uv, K, intr[4:],
                                      flags=cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_ITERATIVE)
        if ok:
            ok, rvec, tvec = cv2.solvePnP(X, o.uv, K, intr[4:], rvec, tvec, useExtrinsicGuess=True,
                                          flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))) \
                or tvec.reshape(3)[2] <= 0:
            out.append(None)
            continue
        out.append(_T(rvec, tvec))
    return out


def camera_graph(observations: list[Observation], n_cameras: int,
                 usable: list[bool]) -> dict[tuple[int, int], list[tuple[int, int, int]]]:
    """Edges (a, b) with a < b -> list of (frame, obs index a, obs index b) over shared frames."""
    by_frame: dict[int, list[int]] = defaultdict(list)
    for i, o in enumerate(observations):
        if usable[i]:
            by_frame[o.frame].append(i)
    edges: dict[tuple[int, int], list[tuple[int, int, int]]] = defaultdict(list)
    for f, idx in by_frame.items():
        for x in range(len(idx)):
            for y in range(x + 1, len(idx)):
                i, j = idx[x], idx[y]
                a, b = observations[i].camera, observations[j].camera
                if a == b:
                    continue
                if a > b:
                    a, b, i, j = b, a, j, i
                edges[(a, b)].append((f, i, j))
    return edges


def init_extrinsics(object_points: np.ndarray, observations: list[Observation],
                    intrinsics: np.ndarray, n_frames: int, camera_names: list[str],
                    ref_camera: int = 0) -> InitResult:
    """Camera poses from the maximum spanning tree of the camera graph; board poses from them."""
    C = intrinsics.shape[0]
    T_cam_board = board_poses_pnp(object_points, observations, intrinsics)
    usable = [T is not None for T in T_cam_board]
    edges = camera_graph(observations, C, usable)
    weight = np.zeros((C, C))
    for (a, b), items in edges.items():
        shared = sum(min(len(observations[i].point_ids), len(observations[j].point_ids))
                     for _f, i, j in items)
        weight[a, b] = weight[b, a] = shared
    n_comp, labels = connected_components(csr_matrix(weight > 0), directed=False)
    if n_comp > 1:
        parts = [[camera_names[c] for c in range(C) if labels[c] == k] for k in range(n_comp)]
        desc = "; ".join(f"{{{', '.join(p)}}}" for p in parts)
        raise CalibrationGraphError(
            f"the cameras fall apart into {n_comp} groups that share no board view: {desc}. "
            f"0 shared views link these groups; add board views seen by cameras of different "
            f"groups at the same time (hold the board between them).")
    # maximum spanning tree = minimum spanning tree of (max + 1 - w) on existing edges
    big = weight.max() + 1.0
    cost = np.where(weight > 0, big - weight, 0.0)
    tree = minimum_spanning_tree(csr_matrix(cost)).toarray()
    adj: dict[int, list[int]] = defaultdict(list)
    tree_edges = []
    for a, b in zip(*np.nonzero(tree)):
        adj[a].append(b)
        adj[b].append(a)
        tree_edges.append((int(min(a, b)), int(max(a, b)), int(weight[a, b])))

    def relative(a: int, b: int) -> np.ndarray:
        """T_a_b (camera b -> camera a) averaged over shared frames."""
        key = (min(a, b), max(a, b))
        Ts, ws = [], []
        for _f, i, j in edges[key]:
            Ti, Tj = T_cam_board[i], T_cam_board[j]
            assert Ti is not None and Tj is not None  # the graph joins usable views only
            T_lo_hi = Ti @ np.linalg.inv(Tj)  # lo camera <- hi camera
            Ts.append(T_lo_hi)
            ws.append(min(len(observations[i].point_ids), len(observations[j].point_ids)))
        T = average_transforms(Ts, np.asarray(ws, dtype=np.float64))
        return T if a == key[0] else np.linalg.inv(T)

    T_cam_ref: list[np.ndarray | None] = [None] * C
    T_cam_ref[ref_camera] = np.eye(4)
    stack = [ref_camera]
    while stack:
        a = stack.pop()
        for b in adj[a]:
            T_a_ref = T_cam_ref[a]
            if T_cam_ref[b] is None and T_a_ref is not None:  # a is on the stack: reached
                # T_b_ref = T_b_a @ T_a_ref
                T_cam_ref[b] = relative(b, a) @ T_a_ref
                stack.append(b)
    # every camera is reached: the view graph is connected (checked above)
    T_reached = [T for T in T_cam_ref if T is not None]
    assert len(T_reached) == C
    # board poses in the reference frame: average over the cameras that saw each frame
    per_frame: dict[int, list[tuple[np.ndarray, float]]] = defaultdict(list)
    for i, o in enumerate(observations):
        if usable[i]:
            per_frame[o.frame].append((np.linalg.inv(T_reached[o.camera]) @ T_cam_board[i],
                                       float(len(o.point_ids))))
    rt_ref_board = np.zeros((n_frames, 6))
    rt_ref_board[:, 5] = 1.0
    for f, poses in per_frame.items():
        rt_ref_board[f] = _rt(average_transforms([T for T, _ in poses],
                                                 np.array([w for _, w in poses])))
    rt_cam_ref = np.stack([_rt(T) for T in T_reached])
    rt_cam_ref[ref_camera] = 0.0
    state = BundleState(intrinsics.copy(), rt_cam_ref, rt_ref_board, ref_camera)
    return InitResult(state=state, board_pose_ok=usable, tree_edges=tree_edges)
