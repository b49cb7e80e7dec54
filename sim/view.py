"""What the camera sees at one table angle, cached by the renderer (one row per pixel)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.projector import ProjectorSpec

__all__ = ["ProjectorLight", "ViewGeometry"]


@dataclass
class ProjectorLight:
    """The part of a projector's light that depends only on geometry, at one angle."""

    spec: ProjectorSpec  # the projector it was computed for
    sel: np.ndarray  # (K,) flat pixel indices of the hit points the projector reaches
    uv: np.ndarray  # (K, 2) float64 their projector pixels (u, v), distortion included
    maps: np.ndarray  # (ceil(K / 1024), 1024, 2) float32 the same as cv2.remap maps, padded
    weight: np.ndarray  # (K, 3) BGR albedo * irradiance of a white pattern, linear


@dataclass
class ViewGeometry:
    """The view at one angle, one row per pixel (flat index ``v * width + u``)."""

    angle: float
    points: np.ndarray  # (H*W, 3) hit points, turntable (world) frame at this angle, mm
    normals: np.ndarray  # (H*W, 3) unit normals facing the camera, world frame
    albedo: np.ndarray  # (H*W, 3) linear RGB
    base: np.ndarray  # (H*W, 3) linear radiance under ambient and room light
    material: np.ndarray | None = None  # (H*W,) int8 index into Renderer.materials; None: all 0
    depth: np.ndarray | None = None  # (H*W,) float32 distance along the optical axis, mm
    electrons: np.ndarray | None = None  # (H, W, 3) BGR blurred signal of ``base``, electrons
    noise_sd: np.ndarray | None = None  # (H, W, 3) its shot + read noise sigma, electrons
    projector: ProjectorLight | None = None  # filled on the first pattern at this angle
