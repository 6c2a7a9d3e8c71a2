"""Synthetic data for the deepcap tests: a small simulated subject written as a subject folder,
a studio rig, and poses. Built with the suite's reference code (rig.*), independent of deepcap."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
from rig.formats.subject import Subject, write_subject
from rig.mesh.graph import (
    EmbeddedGraphConfig,
    attach_landmarks,
    build_embedded_graph,
    node_skin_weights,
)
from rig.mesh.rigidity import RigidityTable, edge_weights, node_rigidity
from rig.rig import Rig
from rig.sim.subject.subject import SimSubject, SimSubjectConfig, make_subject

SUBJECT_VERTICES = 800
"""Template size of the test subject (the generator's minimum is 500)."""
SUBJECT_NODES = 60
"""Graph nodes of the test subject."""


@dataclass
class SubjectFixture:
    """A simulated subject, its folder and the rig (numpy side, built by rig.*)."""

    sim: SimSubject
    subject: Subject
    folder: Path


def make_test_subject(folder: Path, seed: int = 0, n_vertices: int = SUBJECT_VERTICES,
                      n_nodes: int = SUBJECT_NODES) -> SubjectFixture:
    """Draw a small clothed subject (no skirt), build its graph and write its folder."""
    rng = np.random.default_rng(seed)
    sim = make_subject(SimSubjectConfig(n_vertices=n_vertices, texture_size_px=64, dress=False),
                       rng=rng)
    graph = build_embedded_graph(sim.vertices_rest, sim.faces,
                                 EmbeddedGraphConfig(n_nodes=n_nodes))
    table = RigidityTable(tuple(sim.label_names), tuple(float(r) for r in sim.label_rigidity))
    s_i = sim.vertex_rigidity
    skin = sim.skin_weights.astype(np.float32)
    subject = Subject(
        name="S-deepcap-test", vertices=sim.vertices_rest, faces=sim.faces, uv=sim.uv,
        face_uv=sim.faces_uv, texture=sim.texture, skeleton=sim.skeleton, skin_weights=skin,
        node_skin_weights=node_skin_weights(graph, skin), graph=graph,
        landmark_node=attach_landmarks(graph, sim.skeleton.rest_landmarks()),
        rigidity_table=table, vertex_labels=sim.labels, vertex_rigidity=s_i,
        node_rigidity=node_rigidity(graph, s_i), edge_weights=edge_weights(graph, s_i))
    write_subject(subject, folder)
    return SubjectFixture(sim, subject, folder)


def studio_rig(n_cameras: int = 14, seed: int = 1) -> Rig:
    """The simulated ring studio (1024 x 1024, k1 barrel distortion)."""
    return make_studio_rig(StudioRigConfig(n_cameras=n_cameras), rng=np.random.default_rng(seed))


def random_pose(rng: np.random.Generator, limits_rad: np.ndarray, batch: int,
                fraction: float = 0.5) -> np.ndarray:
    """(batch, D) joint angles drawn uniformly inside ``fraction`` of each range (about its
    centre), so the pose prior is zero."""
    lo, hi = limits_rad[:, 0], limits_rad[:, 1]
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * fraction
    return mid + half * rng.uniform(-1.0, 1.0, (batch, len(lo)))


CYLINDER_SKELETON = {
    "format": "studio-skeleton/1",
    "joints": [{"name": "base", "parent": None, "offset_m": [0.0, 0.0, 0.0]},
               {"name": "top", "parent": "base", "offset_m": [0.0, 0.0, 0.5]}],
    "dofs": [{"name": "twist", "joint": "top", "axis": [0.0, 0.0, 1.0],
              "min_rad": -3.2, "max_rad": 3.2},
             {"name": "bend", "joint": "top", "axis": [1.0, 0.0, 0.0],
              "min_rad": -1.0, "max_rad": 1.0}],
    "landmarks": [{"name": "tip", "joint": "top", "offset_m": [0.0, 0.0, 0.5]},
                  {"name": "side", "joint": "base", "offset_m": [0.1, 0.0, 0.2]}],
}
"""A 2-joint skeleton for a unit-height cylinder: the top joint twists about z and bends."""


def cylinder_arrays(radius: float = 0.1, sections: int = 16, rings: int = 21,
                    n_node_rings: int = 11, nodes_per_vertex: int = 4) -> dict:
    """A closed cylinder (z in [0, 1]) with skinning over z in [0.3, 0.7] and a graph of ring
    nodes; keyword arguments of ``deepcap.character.Character.from_arrays``."""
    z = np.linspace(0.0, 1.0, rings)
    a = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    side = np.concatenate([np.column_stack([ring, np.full(sections, zz)]) for zz in z])
    vertices = np.concatenate([side, [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    bottom, top = len(side), len(side) + 1
    faces = []
    for r in range(rings - 1):
        for s in range(sections):
            i, j = r * sections + s, r * sections + (s + 1) % sections
            faces += [[i, j, j + sections], [i, j + sections, i + sections]]
    for s in range(sections):
        faces.append([bottom, (s + 1) % sections, s])
        last = (rings - 1) * sections
        faces.append([top, last + s, last + (s + 1) % sections])
    faces = np.array(faces, dtype=np.int64)
    node_rows = np.linspace(0, rings - 1, n_node_rings).round().astype(int)
    node_vertex = np.concatenate([r * sections + np.arange(0, sections, 4) for r in node_rows])
    nodes = vertices[node_vertex]
    d = np.linalg.norm(vertices[:, None] - nodes[None], axis=-1)  # (N, K)
    order = np.argsort(d, axis=1)[:, :nodes_per_vertex]
    dn = np.take_along_axis(d, order, axis=1)
    w = np.exp(-0.5 * (dn / (dn[:, -1:] + 1e-9)) ** 2)
    w /= w.sum(axis=1, keepdims=True)
    k = len(nodes)
    edges = set()
    for i in range(k):
        for j in np.argsort(np.linalg.norm(nodes - nodes[i], axis=1))[1:5]:
            edges.add((min(i, j), max(i, j)))
    edges = np.array(sorted(edges), dtype=np.int64)

    def skin(zz):
        s = np.clip((zz - 0.3) / 0.4, 0.0, 1.0)
        return np.stack([1.0 - s, s], axis=1)

    landmarks = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 0.2]])
    landmark_node = np.argmin(np.linalg.norm(landmarks[:, None] - nodes[None], axis=-1), axis=1)
    rng = np.random.default_rng(0)
    return dict(vertices=vertices, faces=faces, skeleton=CYLINDER_SKELETON,
                vertex_skin_weights=skin(vertices[:, 2]), node_skin_weights=skin(nodes[:, 2]),
                nodes=nodes, edges=edges, vertex_node_indices=order, vertex_node_weights=w,
                landmark_node=landmark_node, edge_weights=rng.uniform(1.0, 3.0, len(edges)),
                name="cylinder")
