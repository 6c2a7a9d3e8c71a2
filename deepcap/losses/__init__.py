"""The paper's losses, per sample (B,): keypoints (Eq. 6), limits (Eqs. 7-8), silhouette (Eq. 11
and its data-to-model half), keypoint graph (Eq. 12), ARAP (Eq. 13)."""

from deepcap.losses.arap import arap_loss
from deepcap.losses.keypoints import hierarchical_weights, keypoint_loss
from deepcap.losses.kpgraph import keypoint_graph_loss
from deepcap.losses.limits import limit_loss
from deepcap.losses.silhouette import data_to_model_loss, silhouette_loss, silhouette_term

__all__ = ["arap_loss", "data_to_model_loss", "hierarchical_weights", "keypoint_graph_loss",
           "keypoint_loss", "limit_loss", "silhouette_loss", "silhouette_term"]
