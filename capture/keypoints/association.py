"""Choosing the subject among several detected people, by agreement across views and in time.

An OpenPose file holds every person the detector found in one image. Taking the most confident
one picks a bystander wherever the bystander is seen better than the subject. Here the subject is
the person whose detections in the different cameras triangulate to one body, followed from frame
to frame (the idea of Pose2Sim's person association; written from the description, not the code).

Per frame (docs/keypoints.md, "Subject selection"), with ``R`` the subject's landmarks (M, 3) of
the last frame they were found in:

1. **Assign to a 3D pose** (:func:`assign_views`): project a pose X into every camera; in each
   view take the candidate whose confident landmarks lie closest to the projection (median pixel
   distance over the landmarks both have), if that median is below ``gate_frac`` of the
   projected body's size there (diagonal of its landmark box); triangulate X again from the
   assigned views (:func:`rig.geometry.triangulation.triangulate`, confidences as weights) and
   repeat until the assignment stops changing. From the second round the pose is the agreeing
   views' own, and a view agrees only if also within ``tight_factor`` times their median
   distance (or ``tight_floor_frac`` of the body's size): a bystander who overlaps the subject
   in one image lies much further from the triangulated pose than the subject's detections do.
2. **Follow**: with ``R`` known, assign to ``R``; when at least ``min_views`` views agree and
   the new pose's centre lies within the track radius (step 3) of ``R``'s, the frame is done
   and ``R`` becomes the new pose.
3. **Search** (first frame, or too few views agreed): every pair of candidates in two cameras is
   triangulated and grown into a pose by step 1 (pairs already inside a pose are skipped). With
   ``R`` known, only poses whose centre lies within ``track_radius_m`` (plus
   ``track_speed_m_per_frame`` per frame since ``R`` was seen) of ``R``'s centre are the
   subject; at the start, any. Of those the one seen in most views wins, then the one nearest
   ``R`` (at the start: nearest the centre of the capture volume, the point the cameras look
   at, :func:`volume_centre`; a lab's world origin may lie anywhere, on the floor's edge or
   beside the subject).
4. **Nothing found**: every view of the frame is left empty and ``R`` stays. A person that
   agrees with the subject's place in one view only cannot be told from a bystander passing in
   front of or behind the subject.

Steps 2 and 3 both require the new pose's centre to lie within the track radius of ``R``'s, so
views that overlap the subject's old place in the image but triangulate to someone else do not
carry the track away. A view none of whose people agrees is left empty: an unassigned detection
is more likely a bystander than the subject.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from rig.camera import Camera
from rig.formats.keypoints import N_LANDMARKS
from rig.geometry.projection import project
from rig.geometry.triangulation import triangulate


@dataclass
class AssociationConfig:
    """Settings of :func:`associate_subject`."""

    min_confidence: float = 0.4
    """Landmarks below this confidence take no part in the association (the 0.4 threshold)."""
    min_landmarks: int = 4
    """A person needs this many confident landmarks to be a candidate."""
    min_common_landmarks: int = 3
    """Landmarks a candidate and a projected pose must share to be compared."""
    gate_frac: float = 0.2
    """A candidate agrees with a pose when the median pixel distance of its landmarks to the
    pose's projection is below this fraction of the projected body's size (its landmark box
    diagonal): about 0.35 m on a person, far less than the space between two people."""
    tight_factor: float = 4.0
    """Once the pose is triangulated from the agreeing views, a view agrees only if its median
    distance is below this many times theirs (median over the views)..."""
    tight_floor_frac: float = 0.05
    """...or below this fraction of the body's size there (detector noise of a few pixels)."""
    consensus_check: bool = True
    """Judge each assigned view against the pose triangulated from the other views
    (:func:`_consensus_check`)."""
    consensus_min_views: int = 4
    """Assigned views the check needs: the view judged and at least three others. With two
    others the pose fits them almost exactly, their distances to it say nothing of the
    detector's noise, and one noisy correct view can look like an outlier."""
    consensus_factor: float = 4.0
    """A view's person is someone else when its median distance to the other views' pose
    exceeds this many times the median of those views' own distances to it: for detections of
    one person that differ by detector noise the held-out view lies about 1-2 times as far as
    the views that made the pose (they fitted it), so 4 is well beyond noise..."""
    consensus_floor_frac: float = 0.05
    """...and this fraction of the body's projected size there (its landmark box diagonal,
    about 9 cm on a person): a detector's own landmark definitions differ from view to view by
    a few per cent of the body (BlazePose's hips and ankles, docs/keypoints.md), which the
    others' distances need not show."""
    min_views: int = 2
    """Views that must agree on a pose."""
    iterations: int = 4
    """Rounds of (assign views, triangulate) at most."""
    track_radius_m: float = 0.5
    """A pose found by the search continues the subject when its centre lies this close to the
    subject's last centre..."""
    track_speed_m_per_frame: float = 0.05
    """...plus this much per frame since the subject was last found (2.5 m/s at 50 Hz)."""


@dataclass
class AssociationReport:
    """What the association did, counted over (frame, camera) views."""

    views_with_several_people: int = 0
    not_most_confident: int = 0
    """Views where the chosen person is not the most confident one."""
    left_empty: int = 0
    """Views with people of whom none agreed with the subject."""
    searches: int = 0
    """Frames where the subject was searched for (step 3)."""
    frames_without_subject: int = 0
    per_camera_not_most_confident: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def _project(X: np.ndarray, cam: Camera) -> np.ndarray:
    """(M, 3) -> (M, 2) pixels, NaN where X is NaN or behind the camera."""
    out = np.full(X.shape[:-1] + (2,), np.nan)
    ok = np.all(np.isfinite(X), axis=-1)
    if ok.any():
        Xc = X[ok] @ cam.R_cam_world.T + cam.t_cam_world
        front = Xc[:, 2] > 0
        p = np.full((int(ok.sum()), 2), np.nan)
        if front.any():
            p[front] = project(X[ok][front], cam)
        out[ok] = p
    return out


def _distances(cand_uv: np.ndarray, cand_ok: np.ndarray, p: np.ndarray,
               min_common: int) -> np.ndarray:
    """(K,) median pixel distance of each candidate (K, M, 2) to the projection p (M, 2)."""
    common = cand_ok & np.all(np.isfinite(p), axis=-1)[None]
    d = np.linalg.norm(cand_uv - p[None], axis=-1)
    out = np.full(len(cand_uv), np.inf)
    for k in range(len(cand_uv)):
        if common[k].sum() >= min_common:
            out[k] = float(np.median(d[k][common[k]]))
    return out


def _size(p: np.ndarray) -> float:
    ok = np.all(np.isfinite(p), axis=-1)
    if ok.sum() < 2:
        return 0.0
    return float(np.linalg.norm(p[ok].max(axis=0) - p[ok].min(axis=0)))


def _triangulate_assigned(people_uv, people_w, cams, assign) -> np.ndarray:
    views = [c for c, k in enumerate(assign) if k >= 0]
    uv = np.stack([people_uv[c][assign[c]] for c in views])  # (V, M, 2)
    w = np.stack([people_w[c][assign[c]] for c in views])  # (V, M)
    return triangulate(uv, [cams[c] for c in views], w)


def assign_views(X: np.ndarray, people_uv: Sequence[np.ndarray], people_w: Sequence[np.ndarray],
                 cams: Sequence[Camera], cfg: AssociationConfig
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Step 1 of the module doc from the pose X (M, 3).

    Args:
        people_uv: per camera (K_c, M, 2) candidates' pixels; people_w: (K_c, M) their
            confidences, 0 where a landmark takes no part.
    Returns:
        the assignment (C,) (candidate index per camera, -1 none) and the pose triangulated from
        it (M, 3) (``X`` itself when fewer than two views agree).
    """
    C = len(cams)
    assign = np.full(C, -1)
    for it in range(cfg.iterations):
        best = np.full(C, -1)
        dist, size = np.full(C, np.inf), np.zeros(C)
        for c in range(C):
            if len(people_uv[c]) == 0:
                continue
            p = _project(X, cams[c])
            d = _distances(people_uv[c], people_w[c] > 0, p, cfg.min_common_landmarks)
            best[c] = int(np.argmin(d))
            dist[c], size[c] = d[best[c]], _size(p)
        gate = cfg.gate_frac * size
        if it > 0 and np.isfinite(dist).any():
            # X is now triangulated from the agreeing views: a view much further from it than
            # they are holds someone who merely overlaps the subject in that image
            agree = dist < gate
            if agree.sum() >= 2:
                tight = np.maximum(cfg.tight_factor * np.median(dist[agree]),
                                   cfg.tight_floor_frac * size)
                gate = np.minimum(gate, tight)
        new = np.where(dist < gate, best, -1)
        if np.array_equal(new, assign):
            break
        assign = new
        if (assign >= 0).sum() < 2:
            break
        X_new = _triangulate_assigned(people_uv, people_w, cams, assign)
        X = np.where(np.all(np.isfinite(X_new), axis=-1, keepdims=True), X_new, X)
    if cfg.consensus_check:
        assign, X = _consensus_check(assign, X, people_uv, people_w, cams, cfg)
    return assign, X


def _consensus_check(assign: np.ndarray, X: np.ndarray, people_uv, people_w, cams,
                     cfg: AssociationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Each assigned view against the other views' consensus (leave-one-out).

    The gates of :func:`assign_views` compare a view with a pose it helped triangulate: a
    detection of someone else who overlaps the subject in that image pulls the pose towards
    itself and can pass. Here the worst view (largest median distance of its person to the
    projection of the pose triangulated from the *other* assigned views) is judged against the
    others' own distances to that pose: beyond ``consensus_factor`` times their median and
    ``consensus_floor_frac`` of the body's size, its person is replaced by another person in
    the same image who lies within that bound, or the view is dropped; repeated while at least
    ``consensus_min_views`` views are assigned. Returns the assignment and the pose triangulated from it.
    """
    assign = assign.copy()
    for _ in range(2 * len(cams)):  # each round drops a view, replaces one or stops
        if (assign >= 0).sum() < cfg.consensus_min_views:
            break
        views = np.flatnonzero(assign >= 0)
        worst, worst_d, worst_X = -1, -np.inf, None
        for c in views:
            rest = assign.copy()
            rest[c] = -1
            X_c = _triangulate_assigned(people_uv, people_w, cams, rest)
            p = _project(X_c, cams[c])
            d = _distances(people_uv[c][assign[c]:assign[c] + 1],
                           people_w[c][assign[c]:assign[c] + 1] > 0, p,
                           cfg.min_common_landmarks)[0]
            ratio = d / max(_size(p), 1e-9)
            if ratio > worst_d:
                worst, worst_d, worst_X = int(c), ratio, X_c
        if worst < 0 or worst_X is None:
            break
        others = [o for o in views if o != worst]
        res = [_distances(people_uv[o][assign[o]:assign[o] + 1],
                          people_w[o][assign[o]:assign[o] + 1] > 0, _project(worst_X, cams[o]),
                          cfg.min_common_landmarks)[0] for o in others]
        p = _project(worst_X, cams[worst])
        size = _size(p)
        bound = max(cfg.consensus_factor * float(np.median(res)),
                    cfg.consensus_floor_frac * size)
        d_all = _distances(people_uv[worst], people_w[worst] > 0, p, cfg.min_common_landmarks)
        if d_all[assign[worst]] <= bound:
            break
        alt = int(np.argmin(d_all))
        assign[worst] = alt if d_all[alt] <= bound else -1
        X_new = _triangulate_assigned(people_uv, people_w, cams, assign)
        X = np.where(np.all(np.isfinite(X_new), axis=-1, keepdims=True), X_new, X)
    return assign, X


def _centre(X: np.ndarray) -> np.ndarray:
    ok = np.all(np.isfinite(X), axis=-1)
    return X[ok].mean(axis=0) if ok.any() else np.full(3, np.nan)


def volume_centre(cams: Sequence[Camera]) -> np.ndarray:
    """(3,) the centre of the capture volume: the point nearest to every camera's optical axis
    in least squares (where the cameras look). The world origin where the axes do not pin a
    point down (fewer than two cameras, parallel axes) or the point lies behind a camera."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for cam in cams:
        d = cam.R_cam_world[2]  # the optical axis in world coordinates
        P = np.eye(3) - np.outer(d, d)  # distance to the axis, squared = |P (X - o)|^2
        A += P
        b += P @ cam.center_world
    if len(cams) < 2 or np.linalg.cond(A) > 1e6:
        return np.zeros(3)
    X = np.linalg.solve(A, b)
    if any((cam.R_cam_world @ X + cam.t_cam_world)[2] <= 0 for cam in cams):
        return np.zeros(3)
    return X


def _search(people_uv, people_w, cams, cfg) -> list[tuple[np.ndarray, np.ndarray]]:
    """Step 3's poses: (assignment (C,), pose (M, 3)) grown from every pair of candidates."""
    C = len(cams)
    found: list[tuple[np.ndarray, np.ndarray]] = []
    used: list[set[int]] = [set() for _ in range(C)]
    for c in range(C):
        for d in range(c + 1, C):
            for i in range(len(people_uv[c])):
                for j in range(len(people_uv[d])):
                    if i in used[c] and j in used[d]:
                        continue
                    seed = np.full(C, -1)
                    seed[c], seed[d] = i, j
                    X0 = _triangulate_assigned(people_uv, people_w, cams, seed)
                    if np.all(np.isfinite(X0), axis=-1).sum() < cfg.min_common_landmarks:
                        continue
                    assign, X = assign_views(X0, people_uv, people_w, cams, cfg)
                    if (assign >= 0).sum() < cfg.min_views:
                        continue
                    if any(np.array_equal(assign, a) for a, _ in found):
                        continue
                    found.append((assign, X))
                    for e, k in enumerate(assign):
                        if k >= 0:
                            used[e].add(int(k))
    return found


def associate_subject(people_uv: Sequence[Sequence[np.ndarray]],
                      people_conf: Sequence[Sequence[np.ndarray]], cams: Sequence[Camera],
                      frames: np.ndarray, cfg: AssociationConfig | None = None,
                      names: Sequence[str] | None = None
                      ) -> tuple[np.ndarray, AssociationReport]:
    """The subject's candidate in every frame and camera (module doc).

    Args:
        people_uv: ``people_uv[f][c]`` (K, M, 2) pixels of the K people detected in camera c at
            frame f (NaN where missing); people_conf: ``[f][c]`` (K, M) their confidences.
        cams: the C cameras (calibrated for these images).
        frames: (F,) trigger indices (the time between frames widens the track radius).
        names: camera names for the report.
    Returns:
        (F, C) index of the chosen person (-1: none) and the :class:`AssociationReport`.
    """
    cfg = cfg or AssociationConfig()
    cams = list(cams)
    names = list(names) if names is not None else [str(i) for i in range(len(cams))]
    F, C = len(people_uv), len(cams)
    choice = np.full((F, C), -1)
    report = AssociationReport()
    R: np.ndarray | None = None
    last_seen = 0
    start = volume_centre(cams)
    for f in range(F):
        uv_f, w_f = [], []
        for c in range(C):
            u = np.asarray(people_uv[f][c], dtype=np.float64)  # (K, M, 2)
            w = np.asarray(people_conf[f][c], dtype=np.float64)  # (K, M)
            w = np.where((w >= cfg.min_confidence) & np.all(np.isfinite(u), axis=-1), w, 0.0)
            keep = (w > 0).sum(axis=1) >= cfg.min_landmarks
            # people with too few confident landmarks take no part; idx maps back to the file
            idx = np.flatnonzero(keep)
            uv_f.append((u[idx], idx))
            w_f.append(w[idx])
        cand_uv = [u for u, _ in uv_f]
        assign = np.full(C, -1)
        accepted = False
        ref = _centre(R) if R is not None else start
        radius = np.inf
        if R is not None:
            radius = cfg.track_radius_m + cfg.track_speed_m_per_frame * (int(frames[f])
                                                                         - last_seen)
            a, X = assign_views(R, cand_uv, w_f, cams, cfg)
            # views that overlap the subject's old place in the image may still triangulate
            # to someone else: the pose must also stay where the subject can have moved
            if ((a >= 0).sum() >= cfg.min_views
                    and np.linalg.norm(_centre(X) - ref) <= radius):
                assign, R, last_seen, accepted = a, X, int(frames[f]), True
        if not accepted:
            report.searches += 1
            poses = [(a, X) for a, X in _search(cand_uv, w_f, cams, cfg)
                     if np.linalg.norm(_centre(X) - ref) <= radius]
            if poses:
                a, X = min(poses, key=lambda p: (-(p[0] >= 0).sum(),
                                                 float(np.linalg.norm(_centre(p[1]) - ref))))
                assign, R, last_seen = a, X, int(frames[f])
        if (assign < 0).all():
            report.frames_without_subject += 1
        for c in range(C):
            n_people = len(people_conf[f][c])
            if n_people > 1:
                report.views_with_several_people += 1
            k = int(uv_f[c][1][assign[c]]) if assign[c] >= 0 else -1
            choice[f, c] = k
            if n_people > 0 and k < 0 and len(cand_uv[c]) > 0:
                report.left_empty += 1
            if k >= 0 and n_people > 1:
                sums = np.asarray(people_conf[f][c]).sum(axis=1)
                if k != int(np.argmax(sums)):
                    report.not_most_confident += 1
                    report.per_camera_not_most_confident[names[c]] = \
                        report.per_camera_not_most_confident.get(names[c], 0) + 1
    return choice, report


PERSON_RULES = ("auto", "most-confident", "associate")


def select_subject(people: Sequence[Sequence[tuple[np.ndarray, np.ndarray]]],
                   names: Sequence[str], frames: np.ndarray, rig, person: str = "auto",
                   cfg: AssociationConfig | None = None, *, source: str = "the detections"
                   ) -> tuple[np.ndarray, np.ndarray, str, AssociationReport | None]:
    """The subject's landmarks in every frame and camera, from every person detected there.

    Args:
        people: ``people[f][c]`` = (uv (K, M, 2), confidence (K, M)) of the K people detected in
            camera ``names[c]`` at frame f.
        rig: the calibration (:class:`rig.rig.Rig`) or ``None``.
        person: ``most-confident`` (the highest summed confidence), ``associate``
            (:func:`associate_subject`, needs ``rig``) or ``auto`` (``associate`` when there is
            a calibration and some view holds several people, else ``most-confident``).
        source: what the people were read from, for error messages.
    Returns:
        uv (F, C, M, 2) NaN where nobody was chosen, confidence (F, C, M), the rule used and the
        association's report (``None`` for ``most-confident``).
    """
    from rig.errors import ConfigError

    if person not in PERSON_RULES:
        raise ConfigError(f"person must be {', '.join(PERSON_RULES)}, got {person!r}")
    if person == "associate" and rig is None:
        raise ConfigError("choosing the subject by agreement across views needs the calibration "
                          "(pass --calibration)")
    F, C = len(people), len(names)
    several = any(len(people[i][c][1]) > 1 for i in range(F) for c in range(C))
    rule = person if person != "auto" else ("associate" if rig is not None and several
                                            else "most-confident")
    report = None
    if rule == "associate":
        missing_cams = [n for n in names if n not in rig.names]
        if missing_cams:
            raise ConfigError(f"camera(s) {', '.join(missing_cams)} of {source} are not in the "
                              f"calibration (cameras: {', '.join(rig.names)})")
        choice, report = associate_subject([[pc[0] for pc in pf] for pf in people],
                                           [[pc[1] for pc in pf] for pf in people],
                                           [rig[n] for n in names], frames, cfg, names)
    else:
        choice = np.array([[int(np.argmax(people[i][c][1].sum(axis=1)))
                            if len(people[i][c][1]) else -1 for c in range(C)]
                           for i in range(F)], dtype=np.int64).reshape(F, C)
    M = people[0][0][0].shape[1] if F and C else N_LANDMARKS
    uv = np.full((F, C, M, 2), np.nan)
    conf = np.zeros((F, C, M))
    for i in range(F):
        for c in range(C):
            k = choice[i, c]
            if k >= 0:
                uv[i, c], conf[i, c] = people[i][c][0][k], people[i][c][1][k]
    return uv, conf, rule, report
