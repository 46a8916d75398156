"""Hyperbolic autoencoder (Sec. 3.1, App. A): Euclidean VLA hidden states <-> Lorentz memory vectors."""

from echo_vla.hae.checkpoint import CheckpointError, load_hae, read_hae_config, save_hae
from echo_vla.hae.config import HAEConfig
from echo_vla.hae.data import HierarchyEpisode, PairDataset, load_pairs, save_pairs
from echo_vla.hae.losses import LOSS_TERMS, hae_loss, hierarchy_metrics, latent_norm_loss, reconstruction_loss
from echo_vla.hae.model import CURVATURE_RANGE, HyperbolicAutoencoder
from echo_vla.hae.synthetic import HierarchyGenerator, SyntheticHierarchy
from echo_vla.hae.trainer import HAETrainingError, TrainHistory, train_hae

__all__ = [
    "CURVATURE_RANGE",
    "CheckpointError",
    "HierarchyEpisode",
    "PairDataset",
    "load_hae",
    "load_pairs",
    "read_hae_config",
    "save_hae",
    "save_pairs",
    "HAEConfig",
    "HAETrainingError",
    "HierarchyGenerator",
    "HyperbolicAutoencoder",
    "LOSS_TERMS",
    "SyntheticHierarchy",
    "TrainHistory",
    "hae_loss",
    "hierarchy_metrics",
    "latent_norm_loss",
    "reconstruction_loss",
    "train_hae",
]
