"""Mesh utilities, the embedded deformation graph and ARAP rigidity.

- :mod:`rig.mesh.triangle_mesh`  edges, components, closedness, graph Laplacian, decimation,
  surface distances, normals
- :mod:`rig.mesh.graph`          the embedded deformation graph (DeepCap Sec. 3.1, 3.3, 4)
- :mod:`rig.mesh.rigidity`       per-vertex rigidity from clothing labels, node and ARAP edge
  weights
"""

from rig.mesh.graph import (
    EmbeddedGraph,
    EmbeddedGraphConfig,
    attach_landmarks,
    build_embedded_graph,
    node_skin_weights,
)
from rig.mesh.rigidity import (
    DEFAULT_RIGIDITY,
    RigidityTable,
    edge_weights,
    node_rigidity,
    vertex_rigidity,
)
from rig.mesh.triangle_mesh import (
    Closedness,
    DistanceSolver,
    UniformityStats,
    closedness,
    decimate,
    distance_matrix,
    is_closed,
    largest_component,
    mesh_edges,
    uniformity_stats,
    vertex_normals,
)

__all__ = [
    "DEFAULT_RIGIDITY", "Closedness", "DistanceSolver", "EmbeddedGraph", "EmbeddedGraphConfig",
    "RigidityTable", "UniformityStats", "attach_landmarks", "build_embedded_graph", "closedness",
    "decimate", "distance_matrix", "edge_weights", "is_closed", "largest_component", "mesh_edges",
    "node_rigidity", "node_skin_weights", "uniformity_stats", "vertex_normals", "vertex_rigidity",
]
