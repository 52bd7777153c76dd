"""AR-side conversions of a vipose pose ``T_co`` to the conventions AR engines use.

vipose's camera frame is OpenCV's optical frame: x right, y down, z forward
(into the scene). ``T_co`` maps object (mesh) coordinates to it, metres.

- OpenGL: camera x right, y up, looking down -z (right-handed).
  :func:`opengl_model_view`: object -> eye, the model-view matrix.
- ARKit: ``ARCamera.transform``'s local frame is OpenGL's.
  :func:`arkit_world_transform`: the object's world transform (an ``ARAnchor``'s).
- WebXR: view space is OpenGL's. :func:`webxr_reference_transform`: the object
  in the reference space.
- Unity: camera x right, y up, looking down +z (left-handed).
  :func:`unity_local_pose`: position + rotation of the object as a child of the
  camera.

All matrices are 4x4 float64 row-major numpy arrays (``M @ x``);
:func:`column_major` gives the 16 floats OpenGL, WebGL / WebXR
(``Float32Array``) and simd_float4x4 constructors take. Two
caveats the app must get right: ARKit's camera transform is in the sensor's
landscape orientation (the image vipose sees), and the engine's camera image
must be the one vipose tracked (same intrinsics, no crop or mirror).

:func:`gravity_aligned` turns ``T_co`` into the object's pose in a world frame
whose z is up, from the IMU's attitude (``ImuBatch.orientation``, ``q_wb``) and
``T_cam_imu``: what a robot or a map needs when the camera is tilted.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from vipose.protocol.poses import matrix_to_quat, quat_to_matrix

__all__ = [
    "CV_TO_GL",
    "arkit_world_transform",
    "column_major",
    "gravity_aligned",
    "opengl_model_view",
    "unity_local_pose",
    "webxr_reference_transform",
]

CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])
"""OpenCV camera -> OpenGL camera (a half turn about x: y and z flip)."""

_UNITY_CAMERA = np.diag([1.0, -1.0, 1.0])  # OpenCV camera -> Unity camera (y flips)
_UNITY_MESH = {"x": np.diag([-1.0, 1.0, 1.0]), "z": np.diag([1.0, 1.0, -1.0])}


def _rigid(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {T.shape}")
    return T


def opengl_model_view(T_co: np.ndarray) -> np.ndarray:
    """The OpenGL model-view matrix of ``T_co``: object -> OpenGL eye coordinates.

    With a projection matrix built from the same intrinsics, the mesh drawn with
    it lands where vipose saw the object.
    """
    return CV_TO_GL @ _rigid(T_co, "T_co")


def arkit_world_transform(T_co: np.ndarray, camera_transform: np.ndarray) -> np.ndarray:
    """The object's ARKit world transform (e.g. for an ``ARAnchor``).

    Args:
        T_co: object -> OpenCV camera, metres.
        camera_transform: ``ARFrame.camera.transform`` of the tracked frame (the
            camera's pose in ARKit's world, gravity-aligned y up), row-major.
    """
    return _rigid(camera_transform, "camera_transform") @ opengl_model_view(T_co)


def webxr_reference_transform(T_co: np.ndarray, view_transform: np.ndarray) -> np.ndarray:
    """The object's pose in a WebXR reference space (an ``XRRigidTransform``'s matrix).

    Args:
        T_co: object -> OpenCV camera, metres.
        view_transform: ``XRView.transform.matrix`` of the camera view (view ->
            reference space) as a row-major 4x4 (WebXR hands it column-major:
            ``np.array(m).reshape(4, 4).T``).
    """
    return _rigid(view_transform, "view_transform") @ opengl_model_view(T_co)


def unity_local_pose(T_co: np.ndarray, mesh_flip: Literal["x", "z"] = "x"
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(localPosition [x, y, z], localRotation [x, y, z, w]) for an object parented to
    a Unity camera.

    Unity is left-handed (x right, y up, z forward), so both frames are mirrored:
    the camera's y flips, and the mesh's ``mesh_flip`` axis flips, as Unity's
    importers do with the right-handed file vipose tracked (glTFast and the OBJ /
    FBX importers negate x: the default). The two mirrors make the rotation
    proper again: ``R_u = S_cam R S_mesh``, ``t_u = S_cam t``.
    """
    T = _rigid(T_co, "T_co")
    if mesh_flip not in _UNITY_MESH:
        raise ValueError(f"mesh_flip: expected x or z, got {mesh_flip!r}")
    R_u = _UNITY_CAMERA @ T[:3, :3] @ _UNITY_MESH[mesh_flip]
    return _UNITY_CAMERA @ T[:3, 3], matrix_to_quat(R_u)


def gravity_aligned(T_co: np.ndarray, q_wb: np.ndarray,
                    T_cam_imu: np.ndarray | None = None) -> np.ndarray:
    """The object's pose in a gravity-aligned world frame centred on the camera.

    World: z up (against gravity), heading the IMU attitude's (arbitrary, it may
    drift), origin at the camera's optical centre (vipose does not estimate
    where the rig is). ``x_world = T_wo x_obj``.

    Args:
        T_co: object -> OpenCV camera, metres.
        q_wb: IMU attitude [x, y, z, w], body -> world (``ImuBatch.orientation``
            of the sample nearest the pose's stamp).
        T_cam_imu: IMU -> camera (``CameraInfo.T_cam_imu``); None: identity.
    """
    T = _rigid(T_co, "T_co")
    R_ci = np.eye(3) if T_cam_imu is None else _rigid(T_cam_imu, "T_cam_imu")[:3, :3]
    R_wc = quat_to_matrix(np.asarray(q_wb, dtype=np.float64)) @ R_ci.T
    out = np.eye(4)
    out[:3, :3] = R_wc @ T[:3, :3]
    out[:3, 3] = R_wc @ T[:3, 3]
    return out


def column_major(T: np.ndarray) -> list[float]:
    """The 16 entries of a 4x4 matrix column by column (OpenGL / WebGL / simd order)."""
    return [float(v) for v in _rigid(T, "T").T.reshape(-1)]
