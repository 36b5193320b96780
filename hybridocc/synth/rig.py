"""The camera + LiDAR rig of the synthetic benchmark: the real nuScenes rig of one key-frame.

The constants below are copied verbatim (as Python floats) from the mmdet3d v1 info pkl of the
nuScenes demo key-frame (v1.0-mini scene-0061, sample ``ca9a282c9e77460f8360f564131a8af5``;
``images[CAM].cam2img`` / ``images[CAM].lidar2cam`` and ``lidar_points.lidar2ego``), so the
generator needs no file at run time. ``rig_from_v1_infos`` re-derives them from that pkl; a test
checks that both agree exactly.

Frames: LiDAR (LIDAR_TOP) x right, y forward, z up; cameras OpenCV (x right, y down, z forward).
Intrinsics are for the original 1600 x 900 images and are scaled to the rendered size with the
continuous pixel convention (pixel edges at integers): u' = u * W'/1600, v' = v * H'/900.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from hybridocc.data.batch import CAMERA_ORDER

FIXTURE_SAMPLE_TOKEN = "ca9a282c9e77460f8360f564131a8af5"
ORIGINAL_IMAGE_HW = (900, 1600)
"""(H, W) of the images the intrinsics below belong to."""

# fmt: off
_LIDAR2EGO = [
    [0.0020332718268036842, 0.9997040629386902, 0.024241721257567406, 0.9437130093574524],
    [-0.9999805092811584, 0.0021756570786237717, -0.00584863917902112, 0.0],
    [-0.005899650044739246, -0.02422935888171196, 0.9996890425682068, 1.8402299880981445],
    [0.0, 0.0, 0.0, 1.0],
]
_CAM2IMG = {
    "CAM_FRONT": [[1266.417203046554, 0.0, 816.2670197447984], [0.0, 1266.417203046554, 491.50706579294757], [0.0, 0.0, 1.0]],
    "CAM_FRONT_RIGHT": [[1260.8474446004698, 0.0, 807.968244525554], [0.0, 1260.8474446004698, 495.3344268742088], [0.0, 0.0, 1.0]],
    "CAM_FRONT_LEFT": [[1272.5979470598488, 0.0, 826.6154927353808], [0.0, 1272.5979470598488, 479.75165386361925], [0.0, 0.0, 1.0]],
    "CAM_BACK": [[809.2209905677063, 0.0, 829.2196003259838], [0.0, 809.2209905677063, 481.77842384512485], [0.0, 0.0, 1.0]],
    "CAM_BACK_LEFT": [[1256.7414812095406, 0.0, 792.1125740759628], [0.0, 1256.7414812095406, 492.7757465151356], [0.0, 0.0, 1.0]],
    "CAM_BACK_RIGHT": [[1259.5137405846733, 0.0, 807.2529053838625], [0.0, 1259.5137405846733, 501.19579884916527], [0.0, 0.0, 1.0]],
}
_LIDAR2CAM = {
    "CAM_FRONT": [
        [0.9999702572822571, 0.003407371463254094, 0.0069207423366606236, 0.01687305048108101],
        [0.006852706428617239, 0.019589632749557495, -0.9997846484184265, -0.32902389764785767],
        [-0.0035422123037278652, 0.99980229139328, 0.019565701484680176, -0.4292221665382385],
        [0.0, 0.0, 0.0, 1.0]],
    "CAM_FRONT_RIGHT": [
        [0.5515798926353455, -0.833698570728302, -0.026575837284326553, 0.017367525026202202],
        [-0.010314990766346455, 0.02504088170826435, -0.9996331930160522, -0.33812859654426575],
        [0.8340582847595215, 0.5516517162322998, 0.005212453659623861, -0.607800304889679],
        [0.0, 0.0, 0.0, 1.0]],
    "CAM_FRONT_LEFT": [
        [0.5729948878288269, 0.8192594051361084, 0.022154681384563446, 0.13672702014446259],
        [0.0027717179618775845, 0.025095149874687195, -0.9996812343597412, -0.3350239396095276],
        [-0.8195542693138123, 0.5728736519813538, 0.012108637019991875, -0.5106567740440369],
        [0.0, 0.0, 0.0, 1.0]],
    "CAM_BACK": [
        [-0.9999396800994873, 0.004745348822325468, -0.009902726858854294, -0.002994914771988988],
        [0.009939325973391533, 0.007752242963761091, -0.9999205470085144, -0.2787434756755829],
        [-0.0046682036481797695, -0.9999586939811707, -0.0077989413402974606, -1.0075254440307617],
        [0.0, 0.0, 0.0, 1.0]],
    "CAM_BACK_LEFT": [
        [-0.3170582354068756, 0.9480797648429871, 0.024875983595848083, -0.23617663979530334],
        [0.019898653030395508, 0.03287343680858612, -0.9992614388465881, -0.24323907494544983],
        [-0.9481973052024841, -0.31632906198501587, -0.02928830496966839, -0.43581628799438477],
        [0.0, 0.0, 0.0, 1.0]],
    "CAM_BACK_RIGHT": [
        [-0.3569853603839874, -0.9334108829498291, -0.03613242506980896, 0.059676870703697205],
        [-0.005249686539173126, 0.0406852662563324, -0.9991582036018372, -0.27182626724243164],
        [0.9340952038764954, -0.3564951717853546, -0.019424159079790115, -0.49288931488990784],
        [0.0, 0.0, 0.0, 1.0]],
}
# fmt: on


@dataclass(frozen=True)
class CameraRig:
    """Cameras in CAMERA_ORDER. lidar2cam (N, 4, 4), cam2img (N, 3, 3) at ``original_hw``,
    lidar2ego (4, 4), all float64."""

    names: tuple[str, ...]
    lidar2cam: np.ndarray
    cam2img: np.ndarray
    lidar2ego: np.ndarray
    original_hw: tuple[int, int] = ORIGINAL_IMAGE_HW

    def __post_init__(self) -> None:
        n = len(self.names)
        for key, shape in (("lidar2cam", (n, 4, 4)), ("cam2img", (n, 3, 3)), ("lidar2ego", (4, 4))):
            arr = np.asarray(getattr(self, key), dtype=np.float64)
            if arr.shape != shape:
                raise ValueError(f"CameraRig.{key}: expected shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"CameraRig.{key}: contains non-finite values")
            arr.setflags(write=False)
            object.__setattr__(self, key, arr)

    @property
    def num_cameras(self) -> int:
        return len(self.names)

    @property
    def ground_z(self) -> float:
        """Height of the ground plane in the LiDAR frame: minus the LiDAR's height above the ego origin
        (the ego frame has its origin on the ground). The fixture's ~1.4 deg LiDAR tilt is ignored: the
        synthetic world is flat in the LiDAR frame."""
        return -float(self.lidar2ego[2, 3])

    def intrinsics(self, image_hw: tuple[int, int]) -> np.ndarray:
        """(N, 3, 3) intrinsics for images of size (H, W): K' = diag(W/W0, H/H0, 1) @ K."""
        h, w = _check_hw(image_hw)
        scale = np.diag([w / self.original_hw[1], h / self.original_hw[0], 1.0])
        return scale @ self.cam2img

    def lidar2img(self, image_hw: tuple[int, int]) -> np.ndarray:
        """(N, 4, 4) LiDAR -> pixels of an (H, W) image."""
        k4 = np.tile(np.eye(4), (self.num_cameras, 1, 1))
        k4[:, :3, :3] = self.intrinsics(image_hw)
        return k4 @ self.lidar2cam

    def cam2lidar(self) -> np.ndarray:
        """(N, 4, 4) inverse of lidar2cam (p_lidar = R p_cam + t: the legacy sensor2lidar_* pose)."""
        return np.linalg.inv(self.lidar2cam)

    def camera_centres(self) -> np.ndarray:
        """(N, 3) camera centres in the LiDAR frame."""
        return self.cam2lidar()[:, :3, 3]


def _check_hw(image_hw) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in image_hw)
    except (TypeError, ValueError):
        raise ValueError(f"image_hw: expected (H, W) integers, got {image_hw!r}") from None
    if h < 1 or w < 1:
        raise ValueError(f"image_hw: expected positive (H, W), got {image_hw!r}")
    return h, w


def nuscenes_rig() -> CameraRig:
    """The committed rig (constants above), cameras in CAMERA_ORDER."""
    return CameraRig(
        names=tuple(CAMERA_ORDER),
        lidar2cam=np.array([_LIDAR2CAM[n] for n in CAMERA_ORDER]),
        cam2img=np.array([_CAM2IMG[n] for n in CAMERA_ORDER]),
        lidar2ego=np.array(_LIDAR2EGO),
    )


def rig_from_v1_infos(path: str | os.PathLike, index: int = 0) -> CameraRig:
    """Derive the rig from an mmdet3d v1 info pkl (``data_list[index]``), through the safe unpickler."""
    from hybridocc.data.formats import FormatError, safe_load_pickle

    data = safe_load_pickle(path)
    if not isinstance(data, dict) or "data_list" not in data:
        raise FormatError(f"{path}: expected an mmdet3d v1 info pkl with 'data_list'")
    entries = data["data_list"]
    if not isinstance(entries, list) or not 0 <= index < len(entries):
        raise FormatError(f"{path}: data_list has no entry {index}")
    entry = entries[index]
    try:
        images = entry["images"]
        missing = [n for n in CAMERA_ORDER if n not in images]
        if missing:
            raise FormatError(f"{path}: data_list[{index}].images lacks camera(s) {missing}")
        return CameraRig(
            names=tuple(CAMERA_ORDER),
            lidar2cam=np.array([images[n]["lidar2cam"] for n in CAMERA_ORDER], dtype=np.float64),
            cam2img=np.array([images[n]["cam2img"] for n in CAMERA_ORDER], dtype=np.float64),
            lidar2ego=np.array(entry["lidar_points"]["lidar2ego"], dtype=np.float64),
        )
    except (KeyError, TypeError) as err:
        raise FormatError(f"{path}: data_list[{index}] lacks a rig field ({err})") from None
