"""Camera geometry: projection matrices, the batch's ``CameraViews``, projection, back-projection, rays,
spherical mapping.

Conventions
- The *grid frame* is the frame of the occupancy grid: LiDAR for SurroundOcc / SemanticKITTI velodyne,
  ego for Occ3D. ``grid2img`` (4, 4) maps its homogeneous points to ``(u*d, v*d, d, 1)``, with u, v
  pixels of the network input image (after resize/crop/flip) and d the camera z-depth; ``grid2cam``
  maps them to the camera frame. The dataset file formats store ``lidar2img`` / ``lidar2cam`` (LiDAR
  frame); the datasets compose ego->lidar into them where the grid is ego (Occ3D).
- Every frame change of points goes through ``transform_points`` and every projection to pixels
  through ``project_points`` (which uses it).
- Pixel coordinates follow the continuous convention: pixel (i, j) covers [j, j+1) x [i, i+1), its
  centre is (j + 0.5, i + 0.5). Normalised uv = (u / W, v / H) with (H, W) the padded input size.
- Camera frame (OpenCV): x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

DEPTH_EPS = 1e-5


# ----------------------------------------------------------------------------- lidar2img builders
def _as_matrix(value, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def intrinsic_4x4(cam_intrinsic) -> np.ndarray:
    """3x3 (or 3x4 / 4x4 with the 3x3 block meaningful) intrinsics -> 4x4 homogeneous K."""
    arr = np.asarray(cam_intrinsic, dtype=np.float64)
    k = np.eye(4)
    if arr.shape == (3, 3):
        k[:3, :3] = arr
    elif arr.shape in ((3, 4), (4, 4)):
        k[: arr.shape[0], :] = arr
    else:
        raise ValueError(f"cam intrinsic: expected shape (3, 3), (3, 4) or (4, 4), got {arr.shape}")
    if not np.all(np.isfinite(k)):
        raise ValueError("cam intrinsic: contains non-finite values")
    return k


def lidar2cam_from_sensor2lidar(rotation, translation) -> np.ndarray:
    """Legacy infos: p_lidar = R p_cam + t  ->  lidar2cam (4, 4)."""
    r = _as_matrix(rotation, (3, 3), "sensor2lidar_rotation")
    t = _as_matrix(np.asarray(translation).reshape(-1), (3,), "sensor2lidar_translation")
    if abs(np.linalg.det(r)) < 1e-6:
        raise ValueError(f"sensor2lidar_rotation: singular matrix (det {np.linalg.det(r):.3g}), expected a rotation")
    r_inv = np.linalg.inv(r)
    e = np.eye(4)
    e[:3, :3] = r_inv
    e[:3, 3] = -r_inv @ t
    return e


def lidar2img_from_legacy(sensor2lidar_rotation, sensor2lidar_translation, cam_intrinsic) -> np.ndarray:
    """BEVFormer/SurroundOcc infos (``cams[CAM]``) -> lidar2img (4, 4) float64."""
    return intrinsic_4x4(cam_intrinsic) @ lidar2cam_from_sensor2lidar(sensor2lidar_rotation, sensor2lidar_translation)


def lidar2img_from_v1(lidar2cam, cam2img) -> np.ndarray:
    """mmdet3d v1 infos (``images[CAM].lidar2cam`` 4x4, ``cam2img`` 3x3) -> lidar2img (4, 4) float64."""
    return intrinsic_4x4(cam2img) @ _as_matrix(lidar2cam, (4, 4), "lidar2cam")


def image_transform_matrix(
    scale: tuple[float, float] = (1.0, 1.0),
    crop: tuple[float, float] = (0.0, 0.0),
    flip_width: float | None = None,
) -> np.ndarray:
    """4x4 post-projection pixel transform for resize -> crop -> (optional) horizontal flip.

    scale = (sx, sy) multiplies pixel coordinates (new_size / old_size); crop = (x0, y0) is the top-left
    corner of the crop in the resized image; flip_width = width of the final image if flipped
    (u -> W - u). Apply as ``new_lidar2img = M @ lidar2img``.
    """
    sx, sy = scale
    x0, y0 = crop
    m = np.eye(4)
    m[0, 0], m[1, 1] = sx, sy
    # lidar2img rows give (u*d, v*d, d, 1): a pixel offset multiplies the depth row (column 2), not column 3.
    m[0, 2], m[1, 2] = -x0, -y0
    if flip_width is not None:
        f = np.eye(4)
        f[0, 0], f[0, 2] = -1.0, float(flip_width)
        m = f @ m
    return m


# ------------------------------------------------------------------------------------- projection
def transform_points(points: Tensor, matrix: Tensor) -> Tensor:
    """points (..., 3), matrix (..., 4, 4) (leading dims broadcast) -> R p + t (..., 3).

    The one rigid/affine frame change of the project (grid -> camera with ``grid2cam``, or the first
    three rows of a projection with ``grid2img``: (u*d, v*d, d)). Same dtype as the inputs.
    """
    if points.shape[-1:] != (3,) or matrix.shape[-2:] != (4, 4):
        raise ValueError(
            f"transform_points: points must be (..., 3) and matrix (..., 4, 4), got "
            f"{tuple(points.shape)} and {tuple(matrix.shape)}"
        )
    return torch.einsum("...ij,...j->...i", matrix[..., :3, :3], points) + matrix[..., :3, 3]


def project_points(
    points: Tensor, grid2img: Tensor, image_hw: tuple[int, int], eps: float = DEPTH_EPS
) -> tuple[Tensor, Tensor, Tensor]:
    """Project points into every camera.

    points (B, P, 3) in the grid frame; grid2img (B, N, 4, 4) (a batch size of 1 on either side broadcasts);
    image_hw = (H, W) of the (padded) input.
    Returns uv (B, N, P, 2) normalised (u / W, v / H), depth (B, N, P) camera z,
    visible (B, N, P) bool = depth > eps and 0 < u < 1 and 0 < v < 1 (strict, SurroundOcc rule).
    Computed in float32 at least (float64 inputs stay float64); TF32 never used.
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"project_points: points must be (B, P, 3), got {tuple(points.shape)}")
    bp, bl = points.shape[0], grid2img.shape[0] if grid2img.ndim else 0
    if grid2img.ndim != 4 or grid2img.shape[-2:] != (4, 4) or (bl != bp and 1 not in (bl, bp)):
        raise ValueError(
            f"project_points: grid2img must be (B={bp} or 1, N, 4, 4), got {tuple(grid2img.shape)}"
        )
    dtype = torch.float64 if points.dtype == torch.float64 else torch.float32
    pts = points.to(dtype)
    mat = grid2img.to(dtype)
    cam = transform_points(pts.unsqueeze(1), mat.unsqueeze(2))  # (B, 1, P, 3) x (B, N, 1, 4, 4) -> (B, N, P, 3)
    depth = cam[..., 2]
    uv = cam[..., :2] / depth.clamp_min(eps).unsqueeze(-1)
    h, w = image_hw
    uv = uv / torch.tensor([w, h], dtype=dtype, device=uv.device)
    visible = (depth > eps) & (uv[..., 0] > 0) & (uv[..., 0] < 1) & (uv[..., 1] > 0) & (uv[..., 1] < 1)
    visible = visible & torch.isfinite(uv).all(dim=-1)
    return uv, depth, visible


@dataclass
class CameraViews:
    """The cameras of a batch: B samples x N cameras, all in one grid frame (see the module docstring).

    ``project`` (pixels) and ``transform_points`` with ``grid2cam`` (camera frame) are how the model
    maps grid points into the cameras.
    """

    grid2img: Tensor
    """(B, N, 4, 4) float32: grid frame -> input pixels (u*d, v*d, d, 1)."""
    grid2cam: Tensor
    """(B, N, 4, 4) float32: grid frame -> camera frame (OpenCV: x right, y down, z forward)."""
    cam2img: Tensor
    """(B, N, 4, 4) float32: camera frame -> input pixels (intrinsics after augmentation)."""
    image_hw: tuple[int, int]
    """Padded network input size (H, W); normalised uv are (u / W, v / H)."""
    camera_ids: Tensor | None = None
    """(B, N) int64: which of the model's trained cameras (``data.cameras``, its camera embeddings) each view
    is; None = the n-th view is the n-th trained camera (the dataset's cameras are the config's)."""

    def __post_init__(self) -> None:
        shape = tuple(self.grid2img.shape)
        if len(shape) != 4 or shape[-2:] != (4, 4):
            raise ValueError(f"CameraViews: grid2img must be (B, N, 4, 4), got {shape}")
        for name in ("grid2cam", "cam2img"):
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"CameraViews: {name} must be {shape} like grid2img, got {tuple(getattr(self, name).shape)}")
        if len(self.image_hw) != 2:
            raise ValueError(f"CameraViews: image_hw must be (H, W), got {self.image_hw}")
        self.image_hw = (int(self.image_hw[0]), int(self.image_hw[1]))
        if self.camera_ids is not None and tuple(self.camera_ids.shape) != shape[:2]:
            raise ValueError(f"CameraViews: camera_ids must be (B, N) = {shape[:2]}, got {tuple(self.camera_ids.shape)}")

    @property
    def shape(self) -> tuple[int, int]:
        """(B, N): samples and cameras per sample."""
        return int(self.grid2img.shape[0]), int(self.grid2img.shape[1])

    def to(self, device, non_blocking: bool = False) -> "CameraViews":
        move = lambda m: m.to(device, non_blocking=non_blocking)  # noqa: E731
        ids = None if self.camera_ids is None else move(self.camera_ids)
        return CameraViews(move(self.grid2img), move(self.grid2cam), move(self.cam2img), self.image_hw, ids)

    def select(self, index) -> "CameraViews":
        """The views of ``index`` (an index into B, e.g. a slice, a list or a bool mask), keeping N."""
        ids = None if self.camera_ids is None else self.camera_ids[index]
        return CameraViews(self.grid2img[index], self.grid2cam[index], self.cam2img[index], self.image_hw, ids)

    def project(self, points: Tensor, eps: float = DEPTH_EPS) -> tuple[Tensor, Tensor, Tensor]:
        """points (B, P, 3) grid frame -> ``project_points`` (uv (B, N, P, 2), depth (B, N, P), visible (B, N, P))."""
        return project_points(points, self.grid2img, self.image_hw, eps)


def unproject_pixels(pixels: Tensor, depth: Tensor, lidar2img: Tensor) -> Tensor:
    """Inverse projection. pixels (..., 2) in pixel units, depth (...) camera z, lidar2img (..., 4, 4)
    broadcastable -> points (..., 3) in the grid frame."""
    if pixels.shape[-1:] != (2,) or lidar2img.shape[-2:] != (4, 4):
        raise ValueError(
            f"unproject_pixels: pixels must be (..., 2) and lidar2img (..., 4, 4), got "
            f"{tuple(pixels.shape)} and {tuple(lidar2img.shape)}"
        )
    dtype = torch.float64 if pixels.dtype == torch.float64 else torch.float32
    hom = torch.stack(
        [pixels[..., 0] * depth, pixels[..., 1] * depth, depth, torch.ones_like(depth)], dim=-1
    ).to(dtype)
    inv = torch.linalg.inv(lidar2img.to(torch.float64)).to(dtype)
    return torch.einsum("...ij,...j->...i", inv, hom)[..., :3]


@dataclass
class Rays:
    """Rays through pixels. A point at camera z-depth t is ``origins + t * directions``.

    origins (..., 3): camera centres in the grid frame; directions (..., 3): NOT unit length, scaled
    so that moving 1 along the direction increases the camera z-depth by exactly 1.
    """

    origins: Tensor
    directions: Tensor

    def at(self, t: Tensor) -> Tensor:
        """t (..., S) z-depths -> points (..., S, 3)."""
        return self.origins.unsqueeze(-2) + t.unsqueeze(-1) * self.directions.unsqueeze(-2)


def pixel_rays(pixels: Tensor, lidar2img: Tensor) -> Rays:
    """pixels (B, N, R, 2) pixel units; lidar2img (B, N, 4, 4) -> Rays with (B, N, R, 3) tensors."""
    if pixels.ndim != 4 or pixels.shape[-1] != 2 or lidar2img.shape != (*pixels.shape[:2], 4, 4):
        raise ValueError(
            f"pixel_rays: pixels must be (B, N, R, 2) and lidar2img (B, N, 4, 4), got "
            f"{tuple(pixels.shape)} and {tuple(lidar2img.shape)}"
        )
    inv = torch.linalg.inv(lidar2img.to(torch.float64)).to(pixels.dtype if pixels.is_floating_point() else torch.float32)
    origin = inv[..., :3, 3]  # camera centre: image of (0, 0, 0, 1) in camera coords
    # A pixel at depth 1 minus the centre: the ray direction with unit z-depth step.
    dirs = torch.einsum("bnij,bnrj->bnri", inv[..., :3, :3], torch.cat([pixels, torch.ones_like(pixels[..., :1])], -1))
    return Rays(origins=origin.unsqueeze(-2).expand_as(dirs), directions=dirs)


# ------------------------------------------------------------------------------ spherical mapping
def direction_angles(p_cam: Tensor) -> tuple[Tensor, Tensor]:
    """SceneRF angles (degrees) of camera-frame directions p (..., 3) (x right, y down, z forward).

    vertical v = arccos(-y / |p|) (0 = up, 90 = horizon, 180 = down); horizontal h = 180 - atan2(z, x)
    (straight ahead = 90; h grows from left to right: the image's left edge has h < 90, its right
    edge h > 90, as in SceneRF's KITTI range [49.6, 131.1] with cx < W / 2). Points behind the camera
    get h > 180 (right half) or h < 0 (left half, wrapped from > 270).
    """
    norm = p_cam.norm(dim=-1).clamp_min(1e-12)
    v = torch.rad2deg(torch.arccos((-p_cam[..., 1] / norm).clamp(-1.0, 1.0)))
    h = 180.0 - torch.rad2deg(torch.atan2(p_cam[..., 2], p_cam[..., 0]))
    h = torch.where(h > 270.0, h - 360.0, h)  # keep a continuous range around the forward direction
    return h, v


@dataclass(frozen=True)
class SphericalMapping:
    """Angular grid covering a pinhole camera's field of view plus a margin (SceneRF §3.2).

    Built from the intrinsics and image size: the image-covered angle ranges are the extremes over the
    image border, then extended by ``margin_deg = (vertical, horizontal)`` on each side.
    """

    h_range: tuple[float, float]
    v_range: tuple[float, float]

    @classmethod
    def from_intrinsics(cls, k: np.ndarray, image_hw: tuple[int, int], margin_deg=(8.0, 20.0)) -> "SphericalMapping":
        k = np.asarray(k, dtype=np.float64)[:3, :3]
        h, w = image_hw
        n = 64
        us = np.concatenate([np.linspace(0, w, n), np.full(n, w), np.linspace(w, 0, n), np.zeros(n)])
        vs = np.concatenate([np.zeros(n), np.linspace(0, h, n), np.full(n, h), np.linspace(h, 0, n)])
        rays = np.linalg.inv(k) @ np.stack([us, vs, np.ones_like(us)])
        hh, vv = direction_angles(torch.from_numpy(rays.T))
        mv, mh = margin_deg
        return cls(
            h_range=(float(hh.min()) - mh, float(hh.max()) + mh),
            v_range=(float(vv.min()) - mv, float(vv.max()) + mv),
        )

    def to_unit(self, p_cam: Tensor) -> tuple[Tensor, Tensor]:
        """p_cam (..., 3) -> (uv (..., 2) in [0, 1] over the extended FOV, inside (...) bool).

        u grows with h (i.e. from the image's left edge towards its right, like image u; SceneRF's
        orientation), v grows with v (top to bottom, like image v). Points behind the camera or outside
        the extended FOV are ``inside = False``.
        """
        h, v = direction_angles(p_cam)
        u = (h - self.h_range[0]) / (self.h_range[1] - self.h_range[0])
        w = (v - self.v_range[0]) / (self.v_range[1] - self.v_range[0])
        uv = torch.stack([u, w], dim=-1)
        inside = (uv >= 0).all(-1) & (uv <= 1).all(-1) & (p_cam[..., 2] > 0)
        return uv, inside

    def grid_directions(self, sphere_hw: tuple[int, int], dtype=torch.float32) -> Tensor:
        """Unit camera-frame directions of the sphere-grid cell centres: (Hs, Ws, 3)."""
        hs, ws = sphere_hw
        u = (torch.arange(ws, dtype=torch.float64) + 0.5) / ws
        w = (torch.arange(hs, dtype=torch.float64) + 0.5) / hs
        h = self.h_range[0] + u * (self.h_range[1] - self.h_range[0])
        v = self.v_range[0] + w * (self.v_range[1] - self.v_range[0])
        hh, vv = torch.meshgrid(torch.deg2rad(180.0 - h), torch.deg2rad(v), indexing="xy")
        # invert: atan2(z, x) = 180 - h, arccos(-y) = v  ->  y = -cos v, (x, z) = sin v (cos a, sin a)
        y = -torch.cos(vv)
        s = torch.sin(vv)
        d = torch.stack([s * torch.cos(hh), y, s * torch.sin(hh)], dim=-1)
        return d.to(dtype)
