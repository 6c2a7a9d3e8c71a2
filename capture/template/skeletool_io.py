"""The Skeletool character files of the DeepCap / DynaCap datasets: ``.character``,
``.skeleton``, ``.skin``, ``.motion`` (layouts: docs/character-builder.md).

Facts of the public format this module relies on (written from the layout, no code taken):

* ``.skeleton`` ("Skeletool Skeleton Definition V1.0"): ``joints: J`` then one line per joint
  ``name type parent ox oy oz ax ay az scale`` with type ``revolute`` (rotation about the axis
  by the joint parameter) or ``prismatic`` (translation along it), parent ``none`` for the
  root; ``T_j = T_parent Translate(offset) Joint(param)``; then ``markers: M`` (``name parent
  point ox oy oz [size [r g b]]``, offset in the parent joint's frame), ``scaling joints: S``
  (name, count, joint names) and ``dofs: D`` (``name count``, ``limits lo hi`` or
  ``nolimits``, then ``joint weight`` lines: the joint parameter is the sum of weight times
  DOF value). Lengths in millimetres, angles in radians.
* ``.skin`` ("Skeletool character skinning file V1.0"): ``bones:``, one line of bone names
  (a bone is the last joint whose name starts with it), ``vertex weights:``, then per vertex
  ``index bone weight bone weight ...``.
* ``.motion`` ("Skeletool Motion File V1.0"): per frame ``frame p_1 ... p_D`` in DOF order.
* ``.character`` ("skeletool character file v1.0"): sections ``skeleton``, ``mesh``, ``skin``
  (and optionally ``pose``), each followed by a file name relative to the character file.

Mapping to the studio skeleton (rig.skeleton, one joint with several DOFs): the root becomes the
chain ``<root>_tx, _ty, _tz`` (prismatic along x, y, z; the first carries the rest root position
as its offset, so the translation parameters are ``t - t_rest``) then ``<root>_rz, _ry, _rx``
(revolute: R = Rz Ry Rx, our Euler convention); every other joint becomes a chain
``<joint>_0, <joint>_1, ...``, one revolute joint per DOF (offset on the first), or one
DOF-less revolute ``<joint>_0``. Reading groups such chains back into one joint (same name
stem, zero offsets, single child, DOFs in chain order, no marker in the middle); any other
joint stays a joint of its own, so foreign skeletons load as long as each DOF drives one joint
with weight 1 and the root chain is ``tx ty tz rz ry rx``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.errors import FileFormatError
from rig.fileio import atomic_write_text, read_text
from rig.formats.fields import parse_numbers
from rig.formats.obj import read_obj, write_obj
from rig.skeleton import Dof, Joint, Landmark, Skeleton

SKELETON_HEADER = "Skeletool Skeleton Definition V1.0"
SKIN_HEADER = "Skeletool character skinning file V1.0"
MOTION_HEADER = "Skeletool Motion File V1.0"
CHARACTER_HEADER = "skeletool character file v1.0"
MM_PER_M = 1000.0
NO_LIMIT_RAD = 2.0 * np.pi
"""Limits given to a ``nolimits`` DOF (the studio skeleton needs finite limits)."""
_ROOT_SUFFIXES = ("tx", "ty", "tz", "rz", "ry", "rx")
_ROOT_AXES = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1], [0, 1, 0], [1, 0, 0]], float)
ROOT_DOFS = ("root_tx", "root_ty", "root_tz", "root_rx", "root_ry", "root_rz")
"""The six global DOFs written first: translation (mm, relative to the rest root position),
then the Euler angles a, b, g of R = Rz(g) Ry(b) Rx(a)."""


def _num(x: float) -> str:
    return repr(float(x))


@dataclass
class SkeletoolJoint:
    name: str
    kind: str
    """``revolute`` or ``prismatic``."""
    parent: int
    offset: np.ndarray
    """(3,) in file units (mm)."""
    axis: np.ndarray


@dataclass
class SkeletoolSkeleton:
    """A parsed ``.skeleton`` and its studio skeleton."""

    joints: list[SkeletoolJoint]
    dof_names: list[str]
    dof_joint: list[int]
    """Skeletool joint driven by each file DOF."""
    skeleton: Skeleton
    """The studio skeleton (metres)."""
    group: list[int]
    """Studio joint of every Skeletool joint."""
    root_dofs: list[int]
    """File DOF index of (tx, ty, tz, rx, ry, rz) (alpha = (rx, ry, rz))."""
    theta_dofs: list[int]
    """File DOF index of each studio DOF (theta order)."""
    rest_root_m: np.ndarray
    """(3,) rest root position (the first root joint's offset), metres."""
    units_per_m: float = MM_PER_M


# ----------------------------------------------------------------------------------------------
# writing
def skeleton_to_skeletool(skeleton: Skeleton, *, units_per_m: float = MM_PER_M
                          ) -> tuple[str, list[str]]:
    """The ``.skeleton`` text and the Skeletool joint name of every studio joint's last link."""
    lines = [SKELETON_HEADER]
    jl: list[tuple[str, str, str, np.ndarray, np.ndarray]] = []
    last: list[str] = []
    dof_joint: dict[int, str] = {}
    root = skeleton.joints[0]
    parent = "none"
    for k, (suffix, axis) in enumerate(zip(_ROOT_SUFFIXES, _ROOT_AXES, strict=True)):
        name = f"{root.name}_{suffix}"
        off = root.offset_m * units_per_m if k == 0 else np.zeros(3)
        jl.append((name, "prismatic" if suffix[0] == "t" else "revolute", parent, off, axis))
        parent = name
    last.append(parent)
    for j in range(1, skeleton.n_joints):
        joint = skeleton.joints[j]
        parent = last[joint.parent]
        dofs = skeleton.joint_dofs(j)
        links = dofs if dofs else [None]
        for k, d in enumerate(links):
            name = f"{joint.name}_{k}"
            axis = skeleton.dof_axes[d] if d is not None else np.array([1.0, 0.0, 0.0])
            off = joint.offset_m * units_per_m if k == 0 else np.zeros(3)
            jl.append((name, "revolute", parent, off, axis))
            if d is not None:
                dof_joint[d] = name
            parent = name
        last.append(parent)
    lines.append(f"joints: {len(jl)}")
    for name, kind, par, off, axis in jl:
        lines.append(f"  {name} {kind} {par} {' '.join(map(_num, off))} "
                     f"{' '.join(map(_num, axis))} 1.0")
    lines.append(f"markers: {len(skeleton.landmark_defs)}")
    for m in skeleton.landmark_defs:
        off = m.offset_m * units_per_m
        lines.append(f"  {m.name} {last[m.joint]} point {' '.join(map(_num, off))} 10.0 1 0 0")
    lines.append("scaling joints: 0")
    lines.append(f"dofs: {len(ROOT_DOFS) + skeleton.n_dofs}")
    root_joint = {"root_tx": 0, "root_ty": 1, "root_tz": 2, "root_rx": 5, "root_ry": 4,
                  "root_rz": 3}
    for name in ROOT_DOFS:
        lines += [f"  {name} 1", "      nolimits", f"      {jl[root_joint[name]][0]} 1.0"]
    for d, dof in enumerate(skeleton.dofs):
        lines += [f"  {dof.name} 1", f"      limits {_num(dof.min_rad)} {_num(dof.max_rad)}",
                  f"      {dof_joint[d]} 1.0"]
    return "\n".join(lines) + "\n", last


def write_skeleton(path: str | Path, skeleton: Skeleton, *, units_per_m: float = MM_PER_M
                   ) -> None:
    """Write a studio skeleton as a Skeletool ``.skeleton`` (atomic)."""
    atomic_write_text(path, skeleton_to_skeletool(skeleton, units_per_m=units_per_m)[0])


def write_skin(path: str | Path, weights: np.ndarray, bone_names: list[str]) -> None:
    """Write ``weights (N, J)`` as a ``.skin`` (non-zero entries only), bones = joint names."""
    W = np.asarray(weights, dtype=np.float64)
    lines = [SKIN_HEADER, "bones:", "    " + " ".join(bone_names), "vertex weights:"]
    for i, row in enumerate(W):
        nz = np.nonzero(row > 0)[0]
        lines.append(f"    {i} " + " ".join(f"{j} {_num(row[j])}" for j in nz))
    atomic_write_text(path, "\n".join(lines) + "\n")


def write_motion(path: str | Path, skeleton: Skeleton, theta: np.ndarray,
                 root_rotation: np.ndarray, root_translation: np.ndarray, *,
                 frames: np.ndarray | None = None, units_per_m: float = MM_PER_M) -> None:
    """Write poses ``theta (F, D)``, ``root_rotation (F, 3)``, ``root_translation (F, 3)`` (m)
    as a ``.motion`` in the DOF order of :func:`write_skeleton`."""
    theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    alpha = np.atleast_2d(np.asarray(root_rotation, dtype=np.float64))
    t = np.atleast_2d(np.asarray(root_translation, dtype=np.float64))
    frames = np.arange(len(theta)) if frames is None else np.asarray(frames)
    rel = (t - skeleton.rest_root_translation_m) * units_per_m
    rows = np.concatenate([rel, alpha, theta], axis=1)
    lines = [MOTION_HEADER] + [f"{int(f)} " + " ".join(map(_num, r))
                               for f, r in zip(frames, rows, strict=True)]
    atomic_write_text(path, "\n".join(lines) + "\n")


def write_character(folder: str | Path, stem: str, skeleton: Skeleton, vertices: np.ndarray,
                    faces: np.ndarray, weights: np.ndarray, *,
                    units_per_m: float = MM_PER_M) -> Path:
    """Write ``stem.character`` with ``stem.skeleton``, ``stem.obj`` and ``stem.skin``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_skeleton(folder / f"{stem}.skeleton", skeleton, units_per_m=units_per_m)
    write_obj(folder / f"{stem}.obj", np.asarray(vertices, dtype=np.float64) * units_per_m, faces)
    write_skin(folder / f"{stem}.skin", weights, skeleton.joint_names)
    path = folder / f"{stem}.character"
    atomic_write_text(path, f"{CHARACTER_HEADER}\nskeleton\n  {stem}.skeleton\nmesh\n  "
                            f"{stem}.obj\nskin\n  {stem}.skin\n")
    return path


# ----------------------------------------------------------------------------------------------
# reading
def _lines(path: Path) -> list[tuple[int, list[str]]]:
    text = read_text(path)
    return [(n, ln.split()) for n, ln in enumerate(text.splitlines(), 1) if ln.strip()]


def _floats(path: Path, n: int, tokens: list[str], field: str) -> np.ndarray:
    """The finite numbers of line ``n`` (rig.formats.fields.parse_numbers: NaN or infinity is
    a FileFormatError too)."""
    return np.array(parse_numbers(tokens, path, n, camera=None, field=field), dtype=np.float64)


def read_skeleton(path: str | Path, *, units_per_m: float = MM_PER_M) -> SkeletoolSkeleton:
    """Read a Skeletool ``.skeleton`` (V1.0) into a studio skeleton (see the module doc)."""
    path = Path(path)
    lines = _lines(path)
    if not lines or " ".join(lines[0][1]) != SKELETON_HEADER:
        raise FileFormatError(path, f"expected the first line {SKELETON_HEADER!r}",
                              field="header")
    pos = 1

    def expect(word: str, count_tokens: int = 2) -> int:
        nonlocal pos
        if pos >= len(lines):
            raise FileFormatError(path, f"missing '{word}' section", field=word)
        n, tok = lines[pos]
        head = " ".join(tok[:count_tokens - 1])
        if head != word or len(tok) != count_tokens:
            raise FileFormatError(path, f"line {n}: expected '{word} <count>'", field=word)
        pos += 1
        return int(tok[-1])

    joints: list[SkeletoolJoint] = []
    names: dict[str, int] = {}
    parents: list[str] = []
    for _ in range(expect("joints:")):
        n, tok = lines[pos]
        pos += 1
        if len(tok) != 10 or tok[1] not in ("revolute", "prismatic"):
            raise FileFormatError(path, f"line {n}: expected 'name revolute|prismatic parent ox "
                                        "oy oz ax ay az scale'", field="joints")
        nums = _floats(path, n, tok[3:], "joints")
        if nums[6] != 1.0:
            raise FileFormatError(path, f"line {n}: joint scale {nums[6]} is not supported "
                                        "(apply the scale to the offsets)", field="joints")
        axis = nums[3:6] / max(np.linalg.norm(nums[3:6]), 1e-12)
        names[tok[0]] = len(joints)
        parents.append(tok[2])
        joints.append(SkeletoolJoint(tok[0], tok[1], -1, nums[:3], axis))
    for j, p in enumerate(parents):
        if p != "none":
            if p not in names:
                raise FileFormatError(path, f"joint {joints[j].name!r}: unknown parent {p!r}",
                                      field="joints")
            joints[j].parent = names[p]
    markers = []
    for _ in range(expect("markers:")):
        n, tok = lines[pos]
        pos += 1
        if len(tok) < 6 or tok[2] != "point" or tok[1] not in names:
            raise FileFormatError(path, f"line {n}: expected 'name parent point ox oy oz ...'",
                                  field="markers")
        markers.append((tok[0], names[tok[1]], _floats(path, n, tok[3:6], "markers")))
    for _ in range(expect("scaling joints:", 3)):
        n, tok = lines[pos]
        pos += 1 + int(tok[1])
    dof_names, dof_joint, limits = [], [], []
    for _ in range(expect("dofs:")):
        n, tok = lines[pos]
        nj = int(tok[1])
        lim_tok = lines[pos + 1][1]
        if lim_tok[0] == "limits":
            lim = (float(lim_tok[1]), float(lim_tok[2]))
        else:  # "nolimits": the studio skeleton needs finite limits
            lim = (-NO_LIMIT_RAD, NO_LIMIT_RAD)
        if nj != 1:
            raise FileFormatError(path, f"line {n}: DOF {tok[0]!r} drives {nj} joints; coupled "
                                        "DOFs are not supported", field="dofs")
        jn, jt = lines[pos + 2]
        if jt[0] not in names or float(jt[1]) != 1.0:
            raise FileFormatError(path, f"line {jn}: DOF {tok[0]!r} must drive a known joint "
                                        "with weight 1", field="dofs")
        dof_names.append(tok[0])
        dof_joint.append(names[jt[0]])
        limits.append(lim)
        pos += 3
    return _to_studio(path, joints, markers, dof_names, dof_joint, limits, units_per_m)


def _stem(name: str) -> str:
    return name.rsplit("_", 1)[0] if "_" in name else name


def _to_studio(path: Path, joints, markers, dof_names, dof_joint, limits, units_per_m
               ) -> SkeletoolSkeleton:
    children = [[k for k, j in enumerate(joints) if j.parent == i] for i in range(len(joints))]
    # the root chain: tx ty tz (prismatic x y z) then rz ry rx (revolute)
    chain = [next(i for i, j in enumerate(joints) if j.parent == -1)]
    while len(chain) < 6 and len(children[chain[-1]]) == 1:
        chain.append(children[chain[-1]][0])
    kinds = ["prismatic"] * 3 + ["revolute"] * 3
    if len(chain) != 6 or any(joints[c].kind != k or not np.allclose(joints[c].axis, a)
                              for c, k, a in zip(chain, kinds, _ROOT_AXES, strict=True)) \
            or any(np.any(joints[c].offset != 0) for c in chain[1:]):
        raise FileFormatError(path, "the root must be the chain tx ty tz (prismatic along x, y, "
                                    "z) then rz ry rx (revolute), offsets after the first zero",
                              field="joints")
    driven = {j: d for d, j in enumerate(dof_joint)}
    marker_parents = {m[1] for m in markers}
    group = [-1] * len(joints)
    for c in chain:
        group[c] = 0
    out_joints = [Joint(_stem(joints[chain[0]].name), -1, joints[chain[0]].offset / units_per_m)]
    members: list[list[int]] = [chain]
    for i, j in enumerate(joints):
        if group[i] >= 0:
            continue
        p = j.parent
        merge = (p >= 0 and group[p] > 0 and np.all(j.offset == 0) and len(children[p]) == 1
                 and p not in marker_parents and _stem(j.name) == _stem(joints[p].name)
                 and members[group[p]][-1] == p
                 and (i not in driven or p not in driven or driven[p] < driven[i]))
        if merge:
            group[i] = group[p]
            members[group[p]].append(i)
            continue
        group[i] = len(out_joints)
        members.append([i])
        out_joints.append(Joint(_stem(j.name), group[p], j.offset / units_per_m))
    # unique names: fall back to the Skeletool joint name where stems repeat
    stems = [jj.name for jj in out_joints]
    for g, jj in enumerate(out_joints):
        if stems.count(jj.name) > 1:
            jj.name = joints[members[g][0]].name
    root_dofs: list[int | None] = [None] * 6
    theta_dofs: list[int] = []
    dofs: list[Dof] = []
    root_slot = {chain[0]: 0, chain[1]: 1, chain[2]: 2, chain[5]: 3, chain[4]: 4, chain[3]: 5}
    for d, (name, jidx, lim) in enumerate(zip(dof_names, dof_joint, limits, strict=True)):
        if jidx in root_slot:
            root_dofs[root_slot[jidx]] = d
            continue
        theta_dofs.append(d)
        dofs.append(Dof(name, group[jidx], joints[jidx].axis, lim[0], lim[1]))
    roots = [r for r in root_dofs if r is not None]
    if len(roots) != len(root_dofs):
        raise FileFormatError(path, "every root joint needs its own DOF", field="dofs")
    # the DOFs of a studio joint compose in list order, which must be the chain order
    for g in {d.joint for d in dofs}:
        ks = [k for k in range(len(dofs)) if dofs[k].joint == g]
        chain_pos = [members[g].index(dof_joint[theta_dofs[k]]) for k in ks]
        if chain_pos != sorted(chain_pos):
            raise FileFormatError(path, f"the DOFs of joint {out_joints[g].name!r} are not "
                                        "listed in chain order", field="dofs")
    landmarks = [Landmark(name, group[parent], off / units_per_m)
                 for name, parent, off in markers]
    skeleton = Skeleton(out_joints, dofs, landmarks)
    return SkeletoolSkeleton(joints, dof_names, dof_joint, skeleton, group, roots,
                             theta_dofs, joints[chain[0]].offset / units_per_m, units_per_m)


def read_skin(path: str | Path, sk: SkeletoolSkeleton, n_vertices: int | None = None
              ) -> np.ndarray:
    """``(N, J)`` studio skinning weights from a ``.skin`` (rows normalised)."""
    path = Path(path)
    lines = _lines(path)
    if len(lines) < 4 or " ".join(lines[0][1]) != SKIN_HEADER or lines[1][1] != ["bones:"] \
            or " ".join(lines[3][1]) != "vertex weights:":
        raise FileFormatError(path, f"expected {SKIN_HEADER!r}, 'bones:', the bone names and "
                                    "'vertex weights:'", field="header")
    bones = lines[2][1]
    cols = []
    for b in bones:
        hits = [i for i, j in enumerate(sk.joints) if j.name.startswith(b)]
        if not hits:
            raise FileFormatError(path, f"bone {b!r} matches no joint", field="bones")
        cols.append(sk.group[hits[-1]])
    rows = lines[4:]
    n = len(rows) if n_vertices is None else n_vertices
    W = np.zeros((n, sk.skeleton.n_joints))
    for ln, tok in rows:
        i = int(tok[0])
        if not 0 <= i < n:
            raise FileFormatError(path, f"line {ln}: vertex {i} out of range", field="weights")
        vals = tok[1:]
        for k in range(0, len(vals) - 1, 2):
            W[i, cols[int(vals[k])]] += float(vals[k + 1])
    s = W.sum(axis=1, keepdims=True)
    if np.any(s == 0):
        raise FileFormatError(path, f"vertex {int(np.argmax(s[:, 0] == 0))} has no weights",
                              field="weights")
    return W / s


def read_motion(path: str | Path, sk: SkeletoolSkeleton
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(frames (F,), theta (F, D), root_rotation (F, 3), root_translation (F, 3))``."""
    path = Path(path)
    lines = _lines(path)
    if not lines or " ".join(lines[0][1]) != MOTION_HEADER:
        raise FileFormatError(path, f"expected the first line {MOTION_HEADER!r}", field="header")
    n_dofs = len(sk.dof_names)
    rows = []
    for ln, tok in lines[1:]:
        if len(tok) != n_dofs + 1:
            raise FileFormatError(path, f"line {ln}: expected the frame and {n_dofs} values, got "
                                        f"{len(tok)} tokens", field="motion")
        rows.append(_floats(path, ln, tok, "motion"))
    data = np.array(rows).reshape(-1, n_dofs + 1)
    vals = data[:, 1:]
    r = sk.root_dofs
    t = vals[:, r[:3]] / sk.units_per_m + sk.rest_root_m
    alpha = vals[:, r[3:]]
    return data[:, 0].astype(np.int64), vals[:, sk.theta_dofs], alpha, t


def read_character(path: str | Path, *, units_per_m: float = MM_PER_M):
    """``(SkeletoolSkeleton, vertices (N, 3) m, faces (T, 3), weights (N, J))`` of a
    ``.character`` (its mesh an OBJ; OFF meshes are read too)."""
    path = Path(path)
    lines = _lines(path)
    if not lines or " ".join(lines[0][1]).lower() != CHARACTER_HEADER:
        raise FileFormatError(path, f"expected the first line {CHARACTER_HEADER!r}",
                              field="header")
    files = {}
    for k in range(1, len(lines) - 1):
        key = lines[k][1][0]
        if key in ("skeleton", "mesh", "skin", "pose") and len(lines[k][1]) == 1:
            files[key] = path.parent / lines[k + 1][1][0]
    for key in ("skeleton", "mesh", "skin"):
        if key not in files:
            raise FileFormatError(path, f"no '{key}' section", field=key)
    sk = read_skeleton(files["skeleton"], units_per_m=units_per_m)
    if files["mesh"].suffix.lower() == ".off":
        toks = [t for _, t in _lines(files["mesh"])]
        nv, nf = int(toks[1][0]), int(toks[1][1])
        v = np.array([[float(x) for x in t[:3]] for t in toks[2:2 + nv]]) / units_per_m
        f = np.array([[int(x) for x in t[1:4]] for t in toks[2 + nv:2 + nv + nf]])
    else:
        mesh = read_obj(files["mesh"])
        v, f = mesh.vertices / units_per_m, mesh.faces
    W = read_skin(files["skin"], sk, len(v))
    return sk, v, f, W
