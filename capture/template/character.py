"""Rig the reconstructed template: skeleton, skinning weights, embedded graph, rigidity.

Skeleton (:func:`fit_skeleton`): the T-pose's 21 OpenPose-order 2-D keypoints are triangulated
with the calibration (confidence > ``min_confidence``, outlier views dropped), checked to be a
T-pose (a knee that a long skirt hides from every camera is placed between hip and ankle), and
the 23 studio joints placed inside the mesh: limb joints at the centroid of the mesh's
cross-section perpendicular to the limb through the keypoint (for the shoulders, ankles and neck
taken a little further along, clear of the torso, the foot and the shoulders, and carried back),
spine joints at the centroid of horizontal cross-sections at heights interpolated between the hip
and neck keypoints with the reference body's proportions and offsets (docs/skeleton.md), finger
tips at the mesh's extreme point along the forearm. Left and right bone lengths are then made
equal (their mean) and the skeleton built with :func:`rig.skeleton.make_studio_skeleton`.

Skinning (:func:`skinning_weights`): "bone heat" (Baran and Popovic 2007) on the reconstructed
mesh: ``(L + M H) w_j = M H p_j`` per joint j, with L the cotangent Laplacian, M the lumped
vertex areas, p_j the indicator of the vertices whose nearest bone segment belongs to j and H =
``heat / d^2`` (d the distance to that segment); at most 4 weights per vertex. Loose clothing
(labels containing ``skirt``, ``dress`` or ``loose``) gets smooth weights instead: pelvis and
lower spine at the waist, blended towards both hips (split left/right smoothly) down to the
hem, faded into the body weights across a seam band, so a skirt neither tears between the legs
nor follows one thigh.

Graph and rigidity: :func:`rig.mesh.graph.build_embedded_graph` (paper Sec. 4), landmarks to
their nearest node, per-vertex rigidity from clothing labels, node and ARAP edge weights
(:mod:`rig.mesh.rigidity`). Shapes: N vertices, T triangles, J = 23 joints, M = 21 landmarks,
C cameras.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

from rig.errors import ConfigError, FileFormatError, StudioError
from rig.rig import Rig
from rig.skeleton import STUDIO_JOINTS, STUDIO_LANDMARKS, Skeleton, make_studio_skeleton

LANDMARKS = [name for name, _ in STUDIO_LANDMARKS]
JOINTS = [name for name, _ in STUDIO_JOINTS]
MAX_INFLUENCES = 4
LOOSE_WORDS = ("skirt", "dress", "loose")
"""A clothing label containing one of these words gets the loose-clothing skinning."""

# reference body (docs/skeleton.md, 1.75 m): heights above the hip keypoints per metre of
# hip-to-neck keypoint distance (0.515 m there), used to place the spine between the keypoints
_REF_HIP_NECK_M = 1.425 - 0.910
_SPINE_FRACTIONS = {"pelvis": 0.035 / _REF_HIP_NECK_M, "spine_lower": 0.140 / _REF_HIP_NECK_M,
                    "spine_upper": 0.330 / _REF_HIP_NECK_M, "neck": 0.545 / _REF_HIP_NECK_M}
_HEAD_BELOW_EARS = 0.024 / _REF_HIP_NECK_M
_SPINE_BEHIND = {"pelvis": np.zeros(3),
                 "spine_lower": np.array([0.0, 0.010, 0.0]) / _REF_HIP_NECK_M,
                 "spine_upper": np.zeros(3)}
"""The spine joints' offsets from the torso section's centre (+y: the back of a T-pose facing
-y) per metre of hip-to-neck keypoint distance: the reference body's (docs/skeleton.md)."""
_NECK_SECTION_ABOVE = 0.045 / _REF_HIP_NECK_M
"""The neck joint's section is taken this far above it (clear of the shoulders)."""
_SHOULDER_SECTION_OUT = 0.15
"""The shoulder joint's section is taken this fraction of shoulder-to-wrist outwards."""
_ANKLE_SECTION_ABOVE_M = 0.05
"""The ankle joint's section is taken this far up the shin."""
_CLAVICLE_IN = 0.025 / 0.175
"""Clavicle joints sit this fraction of the way from the spine to the shoulder."""
_CLAVICLE_BELOW_SHOULDER = 0.010 / _REF_HIP_NECK_M


# ----------------------------------------------------------------------------------------------
# keypoints
@dataclass
class Keypoints2D:
    """2-D keypoints of C cameras (OpenPose order, :data:`LANDMARKS`)."""

    cameras: list[str]
    uv: np.ndarray
    """``(C, 21, 2)`` pixels of the T-pose frame."""
    confidence: np.ndarray
    """``(C, 21)`` in [0, 1]."""


def read_keypoints(path: str | Path, *, frame: int = 0) -> Keypoints2D:
    """Read ``keypoints.npz`` (``cameras (C,)``, ``frames (F,)``, ``uv (F, C, 21, 2)``,
    ``confidence (F, C, 21)``) or the simulator's ``landmarks2d.npz`` (``visible`` instead of
    ``confidence``). ``frame`` is the frame index (a value of ``frames``)."""
    from rig.formats.arrays import ArraySpec, read_npz

    path = Path(path)
    data = read_npz(path, {"cameras": ArraySpec((None,)), "uv": ArraySpec(kind="f")},
                    {"confidence": ArraySpec(kind="f"), "visible": ArraySpec(kind="b"),
                     "frames": ArraySpec((None,), kind="iu")},
                    expected="keypoints.npz (`studio keypoints`) or the simulator's "
                             "landmarks2d.npz")
    conf = data.get("confidence")
    if conf is None:
        if "visible" not in data:
            raise FileFormatError(path, "needs 'confidence' (or 'visible')", field="confidence")
        conf = data["visible"].astype(np.float64)
    uv = np.asarray(data["uv"], dtype=np.float64)
    frames = np.asarray(data.get("frames", np.arange(uv.shape[0])))
    if uv.ndim != 4 or uv.shape[2:] != (len(LANDMARKS), 2):
        raise FileFormatError(path, f"expected uv (F, C, {len(LANDMARKS)}, 2), got {uv.shape}",
                              field="uv")
    hit = np.nonzero(frames == frame)[0]
    if len(hit) == 0:
        raise FileFormatError(path, f"no frame {frame} (frames {frames.tolist()[:5]}...)",
                              field="frames")
    f = int(hit[0])
    return Keypoints2D([str(c) for c in data["cameras"]], uv[f], np.asarray(conf[f], float))


_KNEE_FRACTION = (0.910 - 0.491) / (0.910 - 0.085)
"""The knee keypoint's place from the hip to the ankle keypoint on the reference body
(docs/skeleton.md) ..."""
_KNEE_FORWARD = (0.005 + _KNEE_FRACTION * 0.030) / (0.910 - 0.085)
"""... and its distance in front of that line (the ankle sits 3 cm behind the hip, the knee
5 mm in front of it), per metre of hip-to-ankle distance."""


def triangulate_landmarks(rig: Rig, keypoints: Keypoints2D, *, min_confidence: float = 0.4,
                          max_reprojection_px: float = 8.0,
                          infer_hidden_knees: bool = True) -> np.ndarray:
    """``(21, 3)`` world landmarks from the 2-D keypoints (outlier views dropped).

    A long skirt or dress can hide the knees from every camera: with ``infer_hidden_knees`` a
    knee seen by fewer than two cameras is placed between its hip and ankle keypoints with the
    reference body's proportions (:data:`_KNEE_FRACTION`).

    Raises:
        StudioError: a landmark seen by fewer than two cameras (names it and its cameras).
    """
    from rig.geometry.projection import project
    from rig.geometry.triangulation import triangulate

    index = {name: i for i, name in enumerate(keypoints.cameras)}
    missing = [c.name for c in rig if c.name not in index]
    if missing:
        raise ConfigError(f"the keypoints have no camera {', '.join(missing)} of the calibration")
    cams = list(rig.cameras)
    uv = np.stack([keypoints.uv[index[c.name]] for c in cams])  # (C, M, 2)
    conf = np.stack([keypoints.confidence[index[c.name]] for c in cams])  # (C, M)
    use = (conf > min_confidence) & np.all(np.isfinite(uv), axis=-1)
    out = np.full((len(LANDMARKS), 3), np.nan)
    hidden_knees = []
    for m, name in enumerate(LANDMARKS):
        views = use[:, m].copy()
        if infer_hidden_knees and name in ("RKnee", "LKnee") and views.sum() < 2:
            hidden_knees.append(name)
            continue
        while True:
            if views.sum() < 2:
                seen = [cams[c].name for c in np.nonzero(views)[0]]
                raise StudioError(
                    f"keypoint {name!r} is seen by fewer than two cameras "
                    f"({', '.join(seen) or 'none'}): it cannot be triangulated; check the "
                    "keypoints file or add views of that body part")
            obs = np.where(views[:, None], uv[:, m], np.nan)[:, None, :]  # (C, 1, 2)
            X = triangulate(obs, cams, weights=conf[:, m:m + 1])[0]
            err = np.array([np.linalg.norm(project(X[None], cams[c])[0] - uv[c, m])
                            if views[c] else 0.0 for c in range(len(cams))])
            worst = int(np.argmax(err))
            if err[worst] <= max_reprojection_px or views.sum() <= 2:
                break
            views[worst] = False
        out[m] = X
    if hidden_knees:
        # the subject faces forward = left x up (docs/skeleton.md: left is +x, forward -y)
        left = out[LANDMARKS.index("LShoulder")] - out[LANDMARKS.index("RShoulder")]
        forward = np.cross(left, [0.0, 0.0, 1.0])
        forward /= max(float(np.linalg.norm(forward)), 1e-9)
    for name in hidden_knees:
        hip, ankle = (out[LANDMARKS.index(name[0] + part)] for part in ("Hip", "Ankle"))
        out[LANDMARKS.index(name)] = (hip + _KNEE_FRACTION * (ankle - hip) + _KNEE_FORWARD
                                      * float(np.linalg.norm(ankle - hip)) * forward)
    return out


def check_tpose(landmarks: np.ndarray, *, max_arm_angle_deg: float = 25.0,
                max_leg_angle_deg: float = 20.0) -> None:
    """Raise :class:`StudioError` naming what is wrong unless ``landmarks (21, 3)`` (z up) show
    a T-pose: upright, arms straight out to the sides and near horizontal, legs near vertical."""
    L = {name: landmarks[i] for i, name in enumerate(LANDMARKS)}
    problems = []
    up = L["Neck"] - L["MidHip"]
    if np.degrees(np.arccos(np.clip(up[2] / np.linalg.norm(up), -1, 1))) > 30.0:
        problems.append("the torso is not upright (MidHip -> Neck is "
                        f"{np.degrees(np.arccos(np.clip(up[2] / np.linalg.norm(up), -1, 1))):.0f}"
                        " degrees from vertical)")
    for side, word in (("R", "right"), ("L", "left")):
        arm = L[f"{side}Wrist"] - L[f"{side}Shoulder"]
        elev = np.degrees(np.arcsin(np.clip(arm[2] / np.linalg.norm(arm), -1, 1)))
        if abs(elev) > max_arm_angle_deg:
            problems.append(f"the {word} arm is {abs(elev):.0f} degrees "
                            f"{'above' if elev > 0 else 'below'} horizontal")
        upper = L[f"{side}Elbow"] - L[f"{side}Shoulder"]
        fore = L[f"{side}Wrist"] - L[f"{side}Elbow"]
        bend = np.degrees(np.arccos(np.clip(upper @ fore / np.linalg.norm(upper)
                                            / np.linalg.norm(fore), -1, 1)))
        if bend > 30.0:
            problems.append(f"the {word} elbow is bent by {bend:.0f} degrees")
        leg = L[f"{side}Ankle"] - L[f"{side}Hip"]
        tilt = np.degrees(np.arccos(np.clip(-leg[2] / np.linalg.norm(leg), -1, 1)))
        if tilt > max_leg_angle_deg:
            problems.append(f"the {word} leg is {tilt:.0f} degrees from vertical")
    across = L["LShoulder"] - L["RShoulder"]
    if across[0] <= 0:
        problems.append("the subject's left shoulder is not on the +x side (the template must "
                        "face -y with its left towards +x, docs/skeleton.md)")
    if problems:
        raise StudioError("the T-pose photos do not show a T-pose: " + "; ".join(problems)
                          + ". Re-take the photos with the arms straight out to the sides")


HAND_REACH_M = 0.25
"""The hands' axes for the limb prior reach this far beyond the wrist keypoints (finger tips of
a 2 m person; slabs beyond the tips hold no vertices and are skipped)."""


def limb_axes(landmarks: np.ndarray) -> list:
    """The limbs whose hull cross-sections keep uncarved corners in a T-pose, for
    :func:`capture.template.limb_prior.limb_prior`: both arms (shoulder to wrist keypoint, round;
    a horizontal ring sees them side-on), both hands (from the wrist keypoint along the
    forearm, flat: ellipses) and both legs (hip to ankle keypoint, ellipses)."""
    from capture.template.limb_prior import LimbAxis

    L = {name: landmarks[i] for i, name in enumerate(LANDMARKS)}
    out = []
    for side in ("R", "L"):
        shoulder, elbow, wrist = L[f"{side}Shoulder"], L[f"{side}Elbow"], L[f"{side}Wrist"]
        # from just outside the shoulder keypoint (the torso is beside it) to the wrist
        out.append(LimbAxis(shoulder, wrist, "circle", (0.02, 0.97)))
        fore = (wrist - elbow) / np.linalg.norm(wrist - elbow)
        out.append(LimbAxis(wrist, wrist + HAND_REACH_M * fore, "ellipse", (0.0, 1.0)))
        # legs: the ring sees them all round, but not between them (each other's shadow) nor
        # just below a skirt; from below the crotch to above the ankle
        out.append(LimbAxis(L[f"{side}Hip"], L[f"{side}Ankle"], "ellipse", (0.3, 0.9)))
    return out


# ----------------------------------------------------------------------------------------------
# joints inside the mesh
def _section_centroid(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray,
                      normal: np.ndarray, near: np.ndarray, radius_m: float) -> np.ndarray | None:
    """Centroid of the mesh's cross-section loop (plane through ``origin`` with ``normal``)
    nearest to ``near``, from the edge/plane intersections within ``radius_m`` of ``near``."""
    d = (vertices - origin) @ normal
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    cross = np.sign(d[e[:, 0]]) != np.sign(d[e[:, 1]])
    e = e[cross]
    if len(e) == 0:
        return None
    t = d[e[:, 0]] / (d[e[:, 0]] - d[e[:, 1]])
    pts = vertices[e[:, 0]] + t[:, None] * (vertices[e[:, 1]] - vertices[e[:, 0]])
    pts = pts[np.linalg.norm(pts - near, axis=1) < radius_m]
    if len(pts) < 6:
        return None
    return pts.mean(axis=0)


def winding_numbers(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalised winding number ``(P,)`` of a closed mesh at ``points (P, 3)`` (1 inside)."""
    tri = vertices[faces]
    out = np.zeros(len(points))
    for i, p in enumerate(points):
        a, b, c = (tri[:, k] - p for k in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc
               + np.einsum("ij,ij->i", b, c) * la + np.einsum("ij,ij->i", c, a) * lb)
        out[i] = np.sum(2.0 * np.arctan2(num, den)) / (4.0 * np.pi)
    return out


def place_joints(landmarks: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(23, 3)`` rest joint positions (:data:`JOINTS` order) inside the mesh."""
    L = {name: landmarks[i] for i, name in enumerate(LANDMARKS)}
    J: dict[str, np.ndarray] = {}
    up = np.array([0.0, 0.0, 1.0])
    hip_mid = 0.5 * (L["RHip"] + L["LHip"])
    scale = float(L["Neck"][2] - hip_mid[2])
    if scale <= 0.1:
        raise StudioError(f"the neck keypoint is only {scale:.2f} m above the hips: not a "
                          "standing T-pose")

    def centred(p: np.ndarray, axis: np.ndarray, radius: float, *, at_m: float = 0.0
                ) -> np.ndarray:
        """``p`` moved across ``axis`` onto the centre of the mesh's cross-section; with
        ``at_m`` the section is taken that far along the axis (where it is clean of the
        neighbouring part: above the shoulders, the foot, the torso) and its centre carried
        back parallel to the axis."""
        a = axis / np.linalg.norm(axis)
        q = p + at_m * a
        c = _section_centroid(vertices, faces, q, a, q, radius)
        if c is None:
            return p
        # keep the keypoint's position along the axis, take the section's centre across it
        return p + (c - q) - ((c - q) @ a) * a

    for name, frac in _SPINE_FRACTIONS.items():
        p = hip_mid + up * frac * scale
        if name == "neck":
            # the neck's own section, above the shoulders
            J[name] = centred(p, up, 0.1, at_m=_NECK_SECTION_ABOVE * scale)
        else:
            # the spine runs behind the torso section's centre (reference body)
            J[name] = centred(p, up, 0.2 * scale / 0.515 + 0.05) + _SPINE_BEHIND[name] * scale
    J["head"] = centred(0.5 * (L["REar"] + L["LEar"]) - up * _HEAD_BELOW_EARS * scale, up, 0.15)
    for side, s in (("R", "r"), ("L", "l")):
        shoulder, elbow, wrist = L[f"{side}Shoulder"], L[f"{side}Elbow"], L[f"{side}Wrist"]
        arm = wrist - shoulder
        # the arm's section beyond the armpit (at the keypoint it runs into the torso)
        J[f"{s}_shoulder"] = centred(shoulder, arm, 0.08,
                                     at_m=_SHOULDER_SECTION_OUT * float(np.linalg.norm(arm)))
        J[f"{s}_elbow"] = centred(elbow, arm, 0.07)
        J[f"{s}_wrist"] = centred(wrist, wrist - elbow, 0.06)
        fore = (J[f"{s}_wrist"] - J[f"{s}_elbow"])
        fore /= np.linalg.norm(fore)
        # finger tips: the mesh's farthest point along the forearm near the hand
        rel = vertices - J[f"{s}_wrist"]
        along = rel @ fore
        lateral = np.linalg.norm(rel - along[:, None] * fore, axis=1)
        hand = (along > 0) & (lateral < 0.08)
        reach = float(along[hand].max()) if np.any(hand) else 0.18
        J[f"{s}_hand"] = J[f"{s}_wrist"] + fore * reach
        clav = J["spine_upper"] + _CLAVICLE_IN * (J[f"{s}_shoulder"] - J["spine_upper"])
        clav[2] = J[f"{s}_shoulder"][2] - _CLAVICLE_BELOW_SHOULDER * scale
        J[f"{s}_clavicle"] = clav
        hip, knee, ankle = L[f"{side}Hip"], L[f"{side}Knee"], L[f"{side}Ankle"]
        J[f"{s}_hip"] = hip
        J[f"{s}_knee"] = centred(knee, hip - ankle, 0.09)
        # the shin's section above the foot (at the ankle keypoint it cuts the instep)
        J[f"{s}_ankle"] = centred(ankle, knee - ankle, 0.07, at_m=_ANKLE_SECTION_ABOVE_M)
        toe = L[f"{side}BigToe"]
        ball = J[f"{s}_ankle"] + 0.7 * (toe - J[f"{s}_ankle"])
        ball[0] = J[f"{s}_ankle"][0]
        ball[2] = max(0.35 * J[f"{s}_ankle"][2], 0.01)
        J[f"{s}_toe"] = ball
    return _symmetric_bones(np.stack([J[name] for name in JOINTS]))


def _symmetric_bones(P: np.ndarray) -> np.ndarray:
    """Give each left/right pair of limb bones the mean of their lengths (directions kept)."""
    P = P.copy()
    index = {name: i for i, name in enumerate(JOINTS)}
    parents = {name: parent for name, parent in STUDIO_JOINTS if parent is not None}
    chains = (("shoulder", "elbow", "wrist", "hand"), ("hip", "knee", "ankle", "toe"))
    for chain in chains:
        for child_part in chain[1:]:
            r, l = index[f"r_{child_part}"], index[f"l_{child_part}"]
            pr, pl = index[parents[f"r_{child_part}"]], index[parents[f"l_{child_part}"]]
            length = 0.5 * (np.linalg.norm(P[r] - P[pr]) + np.linalg.norm(P[l] - P[pl]))
            for j, pj in ((r, pr), (l, pl)):
                d = P[j] - P[pj]
                shift = P[pj] + d / np.linalg.norm(d) * length - P[j]
                # move the child and everything below it
                below = [j] + [k for k in range(j + 1, len(JOINTS)) if _descends(k, j)]
                P[below] += shift
    return P


def _descends(k: int, j: int) -> bool:
    parents = [(-1 if p is None else JOINTS.index(p)) for _, p in STUDIO_JOINTS]
    while k >= 0:
        k = parents[k]
        if k == j:
            return True
    return False


def fit_skeleton(landmarks: np.ndarray, vertices: np.ndarray, faces: np.ndarray, *,
                 check_pose: bool = True) -> Skeleton:
    """The studio skeleton of a T-pose template from its 3-D landmarks ``(21, 3)``."""
    if check_pose:
        check_tpose(landmarks)
    joints = place_joints(landmarks, vertices, faces)
    wn = winding_numbers(vertices, faces, joints)
    outside = [JOINTS[i] for i in np.nonzero(wn < 0.5)[0]
               if JOINTS[i] not in ("r_hand", "l_hand")]
    if outside:
        raise StudioError(f"joints {', '.join(outside)} fall outside the reconstructed mesh: the "
                          "keypoints and the silhouettes disagree (check the calibration and that "
                          "the keypoints belong to these photos)")
    return make_studio_skeleton(joints, landmarks)


# ----------------------------------------------------------------------------------------------
# skinning
def _bone_segments(skeleton: Skeleton) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(joint, start, end): a joint owns the segments to its children; a leaf the segment to its
    farthest landmark; the head also the segment to the top of the skull."""
    P = skeleton.rest_joint_positions()
    Lm = skeleton.rest_landmarks()
    segs = []
    for j in range(skeleton.n_joints):
        kids = np.nonzero(skeleton.parents == j)[0]
        for c in kids:
            segs.append((j, P[j], P[c]))
        if len(kids) == 0:
            own = np.nonzero(skeleton.landmark_joints == j)[0]
            end = (Lm[own[np.argmax(np.linalg.norm(Lm[own] - P[j], axis=1))]] if len(own)
                   else P[j])
            segs.append((j, P[j], end))
    head = skeleton.joint_index("head")
    neck = skeleton.joint_index("neck")
    segs.append((head, P[head], P[head] + (P[head] - P[neck]) * 0.8))
    return segs


def _segment_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((q - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(q - (a + t[:, None] * ab), axis=1)


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray
                        ) -> tuple[sparse.csr_matrix, np.ndarray]:
    """``(L (N, N) positive semi-definite cotangent stiffness, M (N,) lumped areas)``."""
    n = len(vertices)
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    rows, cols, vals = [], [], []
    for (_, j, k), (a, b, c) in (((0, 1, 2), (v0, v1, v2)), ((1, 2, 0), (v1, v2, v0)),
                                 ((2, 0, 1), (v2, v0, v1))):
        u, w = b - a, c - a  # the angle at a faces edge (j, k)
        cot = np.einsum("ij,ij->i", u, w) / np.maximum(np.linalg.norm(np.cross(u, w), axis=1),
                                                       1e-12)
        rows += [faces[:, j], faces[:, k]]
        cols += [faces[:, k], faces[:, j]]
        vals += [0.5 * cot, 0.5 * cot]
    W = sparse.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(n, n)).tocsr()
    L = sparse.diags(np.asarray(W.sum(axis=1)).ravel()) - W
    area = 0.5 * np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1)
    M = np.bincount(faces.reshape(-1), np.repeat(area / 3.0, 3), minlength=n)
    return L.tocsr(), M


def sparsify(W: np.ndarray, k: int = MAX_INFLUENCES, floor: float = 1e-3) -> np.ndarray:
    """The ``k`` largest weights per row (none below ``floor``), rows normalised."""
    W = np.clip(np.asarray(W, dtype=np.float64), 0.0, None)
    order = np.argsort(-W, axis=1)
    keep = np.zeros_like(W, dtype=bool)
    np.put_along_axis(keep, order[:, :k], True, axis=1)
    W = np.where(keep & (W > floor), W, 0.0)
    empty = W.sum(axis=1) == 0
    W[empty, order[empty, 0]] = 1.0
    return W / W.sum(axis=1, keepdims=True)


def bone_heat_weights(skeleton: Skeleton, vertices: np.ndarray, faces: np.ndarray, *,
                      heat: float = 1.0) -> np.ndarray:
    """``(N, J)`` bone-heat skinning weights (see the module doc), at most 4 per vertex."""
    segs = _bone_segments(skeleton)
    dist = np.stack([_segment_distance(vertices, a, b) for _, a, b in segs], axis=1)
    owner = np.array([j for j, _, _ in segs])
    nearest = np.argmin(dist, axis=1)
    d = np.maximum(dist[np.arange(len(vertices)), nearest], 1e-3)
    L, M = cotangent_laplacian(vertices, faces)
    H = heat / d ** 2
    solver = splu((L + sparse.diags(M * H)).tocsc())
    W = np.zeros((len(vertices), skeleton.n_joints))
    for j in range(skeleton.n_joints):
        p = (owner[nearest] == j).astype(np.float64)
        if p.any():
            W[:, j] = solver.solve(M * H * p)
    return sparsify(W)


def loose_cloth_weights(skeleton: Skeleton, vertices: np.ndarray, top_z: float, hem_z: float,
                        half_width_m: float) -> np.ndarray:
    """``(N, J)`` smooth skirt weights: pelvis/lower spine at the waist, hips towards the hem."""
    h = np.clip((top_z - vertices[:, 2]) / max(top_z - hem_z, 1e-3), 0.0, 1.0)
    pelvis = skeleton.rest_joint_positions()[skeleton.joint_index("pelvis")]
    side = 0.5 + 0.5 * np.tanh((vertices[:, 0] - pelvis[0]) / max(half_width_m, 1e-3))
    W = np.zeros((len(vertices), skeleton.n_joints))
    hips = 0.55 * h ** 1.5
    spine = 0.25 * (1.0 - h) ** 2
    W[:, skeleton.joint_index("spine_lower")] = spine
    W[:, skeleton.joint_index("pelvis")] = 1.0 - spine - hips
    W[:, skeleton.joint_index("l_hip")] = hips * side
    W[:, skeleton.joint_index("r_hip")] = hips * (1.0 - side)
    return W


def skinning_weights(skeleton: Skeleton, vertices: np.ndarray, faces: np.ndarray,
                     loose: np.ndarray | None = None, *, seam_m: float = 0.04) -> np.ndarray:
    """``(N, J)`` float64 skinning weights: bone heat, loose clothing blended in (module doc).

    Args:
        loose: ``(N,)`` bool, vertices of loose clothing (skirts, dresses); optional.
    """
    W = bone_heat_weights(skeleton, vertices, faces)
    if loose is None or not np.any(loose):
        return W
    P = skeleton.rest_joint_positions()
    top_z = float(vertices[loose, 2].max())
    hem_z = float(vertices[loose, 2].min())
    half = 0.5 * abs(P[skeleton.joint_index("l_hip"), 0] - P[skeleton.joint_index("r_hip"), 0])
    cloth = loose_cloth_weights(skeleton, vertices, top_z, hem_z, half)
    # fade: 1 inside the clothing, falling to 0 over seam_m (geodesic-ish, through the mesh)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(vertices[loose]).query(vertices)
    fade = np.where(loose, 1.0, np.clip(1.0 - d / seam_m, 0.0, 1.0))
    fade = fade * fade * (3.0 - 2.0 * fade)
    return sparsify((1.0 - fade[:, None]) * W + fade[:, None] * cloth)


# ----------------------------------------------------------------------------------------------
# clothing labels
def transfer_labels(vertices: np.ndarray, source_points: np.ndarray,
                    source_labels: np.ndarray) -> np.ndarray:
    """``(N,)`` label of each vertex: that of the nearest source point."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(np.asarray(source_points, dtype=np.float64)).query(vertices)
    return np.asarray(source_labels)[idx]


def labels_from_images(vertices: np.ndarray, faces: np.ndarray, cameras: list,
                       label_images: list[np.ndarray], n_labels: int) -> np.ndarray:
    """``(N,)`` label per vertex by a cos^2-weighted vote of the cameras that see it.

    ``label_images[c]`` is ``(H, W)`` int with the label index per pixel (-1 or >= n_labels:
    no label).
    """
    import cv2

    from capture.template.hull import UndistortedView, depth_maps
    from rig.mesh.triangle_mesh import vertex_normals

    views = [UndistortedView(c) for c in cameras]
    n = vertex_normals(vertices, faces)
    votes = np.zeros((len(vertices), n_labels))
    for view, img, depth in zip(views, label_images, depth_maps(views, vertices, faces),
                                strict=True):
        dmap = cv2.erode(depth, np.ones((3, 3), np.uint8))
        canvas = view.warp(np.asarray(img, dtype=np.float32), cv2.INTER_NEAREST, -1.0)
        uv, z = view.project(vertices)
        ok = view.inside(uv)
        ij = np.rint(np.where(ok[:, None], uv, 0)).astype(np.int64)
        ok &= z <= dmap[ij[:, 1], ij[:, 0]] + 0.005
        lab = canvas[ij[:, 1], ij[:, 0]].astype(np.int64)
        ok &= (lab >= 0) & (lab < n_labels)
        to_cam = view.camera.center_world - vertices
        to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
        w = np.clip(np.einsum("ij,ij->i", n, to_cam), 0, 1) ** 2
        np.add.at(votes, (np.nonzero(ok)[0], lab[ok]), w[ok])
    return np.argmax(votes, axis=1).astype(np.int64)
