"""Where the camera is: the rigid transform between the sensor frame and the robot base frame.

The sensor frame has OpenCV camera axes (x right, y down, z along the optical axis). The base frame
has z up. The camera is configured by its optical centre and a point it looks at, both in the base
frame (``gestures.camera_position_in_base_m``, ``gestures.camera_target_in_base_m``), with the image
x axis kept horizontal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellctl.config import CellConfig, ConfigError

UP_IN_BASE = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, eq=False)
class SensorGeometry:
    """``p_in_base = rotation_base_from_sensor @ p_in_sensor + sensor_in_base_m``."""

    rotation_base_from_sensor: np.ndarray  # (3, 3)
    sensor_in_base_m: np.ndarray  # (3,)

    def __post_init__(self) -> None:
        rot = np.array(self.rotation_base_from_sensor, dtype=np.float64)
        pos = np.array(self.sensor_in_base_m, dtype=np.float64)
        if rot.shape != (3, 3) or pos.shape != (3,):
            raise ValueError("rotation must be 3x3 and position a 3-vector")
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0.0:
            raise ValueError("rotation_base_from_sensor is not a proper rotation")
        for name, value in (("rotation_base_from_sensor", rot), ("sensor_in_base_m", pos)):
            value.flags.writeable = False
            object.__setattr__(self, name, value)

    @classmethod
    def look_at(cls, position_in_base_m: np.ndarray, target_in_base_m: np.ndarray) -> SensorGeometry:
        """A camera at ``position`` whose optical axis passes through ``target``, image x horizontal."""
        position = np.asarray(position_in_base_m, dtype=np.float64)
        z_axis = np.asarray(target_in_base_m, dtype=np.float64) - position
        if np.linalg.norm(z_axis) < 1e-6:
            raise ValueError("camera target coincides with the camera position")
        z_axis /= np.linalg.norm(z_axis)
        x_axis = np.cross(z_axis, UP_IN_BASE)
        if np.linalg.norm(x_axis) < 1e-3:
            raise ValueError("camera looks straight up or down; the image x axis is undefined")
        x_axis /= np.linalg.norm(x_axis)
        y_axis = np.cross(z_axis, x_axis)
        return cls(np.column_stack([x_axis, y_axis, z_axis]), position)

    @classmethod
    def from_config(cls, config: CellConfig) -> SensorGeometry:
        g = config.gestures
        try:
            return cls.look_at(np.array(g.camera_position_in_base_m), np.array(g.camera_target_in_base_m))
        except ValueError as exc:
            raise ConfigError("gestures.camera_target_in_base_m", str(exc)) from None

    def to_base(self, p_in_sensor: np.ndarray) -> np.ndarray:
        """Points (..., 3) from the sensor frame to the base frame."""
        return np.asarray(p_in_sensor) @ self.rotation_base_from_sensor.T + self.sensor_in_base_m

    def to_sensor(self, p_in_base: np.ndarray) -> np.ndarray:
        """Points (..., 3) from the base frame to the sensor frame."""
        return (np.asarray(p_in_base) - self.sensor_in_base_m) @ self.rotation_base_from_sensor

    def direction_to_base(self, d_in_sensor: np.ndarray) -> np.ndarray:
        return np.asarray(d_in_sensor) @ self.rotation_base_from_sensor.T

    @property
    def up_in_sensor(self) -> np.ndarray:
        """The base frame's +z (vertical up) in sensor coordinates."""
        return self.rotation_base_from_sensor.T @ UP_IN_BASE


IMAGE_UP = np.array([0.0, -1.0, 0.0])  # "up" for normalised image coordinates (y grows downwards)
