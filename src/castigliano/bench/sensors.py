"""Sensor models of the bench: encoders, IMU pitch, IMU accelerometer and gyro, optional base
position, force plates.

Every measured signal is ``quantize(true + noise)`` with Gaussian noise of standard deviation
``*_noise`` and a uniform quantizer of step ``2 pi / 2^bits`` per turn of the shaft the encoder
sits on. The motor encoder sits before the gearbox, so its step at the joint is divided by the
gear ratio: with the defaults 14 bit x 100 = 3.8e-6 rad, 12x finer than the 17-bit link
encoder (4.8e-5 rad).

The IMU's accelerometer and gyro (``imu.acc_x``, ``imu.acc_z``, ``imu.gyro_y``) read
``true + bias + noise``: a constant bias per axis drawn once per run and Gaussian white noise
per sample, both from a generator of their own (seeded from the same seed), so that adding them
left every other column's noise draws, and thus the other columns, unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_IMU_STREAM = 0x494D55  # "IMU": the second entropy word of the accelerometer/gyro generator


@dataclass(frozen=True)
class SensorModel:
    """Noise and resolution of the bench's sensors (defaults: a realistic exoskeleton).

    Attributes:
        link_bits: link-side absolute encoder resolution [bit per turn].
        link_noise: link encoder noise, standard deviation [rad].
        motor_bits: motor-side encoder resolution [bit per motor turn].
        gear_ratio: motor turns per joint turn (the motor encoder is that much finer).
        motor_noise: motor encoder noise at the joint, standard deviation [rad].
        imu_noise: base pitch noise of the IMU-like sensor, standard deviation [rad].
        imu_bias: constant pitch bias [rad].
        imu_position: position of the accelerometer and gyro on the base (pelvis) body, in the
            base frame [m]; the IMU frame is the base frame.
        accel_noise: accelerometer white noise per axis, standard deviation per sample [m/s^2].
        accel_bias_std: standard deviation of the accelerometer's constant bias per axis, drawn
            once per run [m/s^2].
        gyro_noise: gyro white noise, standard deviation per sample [rad/s].
        gyro_bias_std: standard deviation of the gyro's constant bias, drawn once per run [rad/s].
        base_position: log ``base.x``, ``base.z`` (a motion-capture-like measurement). Off by
            default: a real exoskeleton has no such sensor, and the log format reconstructs the
            base position from the stance-foot kinematics.
        base_position_noise: its noise, standard deviation [m].
        plate_force_noise: force-plate noise on each force component, standard deviation [N].
        plate_moment_noise: force-plate noise on each moment component, standard deviation [N m].
        seed: seed of the noise generator; ``None`` takes the ``seed`` given to ``simulate``.
    """

    link_bits: int = 17
    link_noise: float = 2e-5
    motor_bits: int = 14
    gear_ratio: float = 100.0
    motor_noise: float = 2e-6
    imu_noise: float = 2e-4
    imu_bias: float = 0.0
    imu_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # MEMS IMU at 1 kHz, e.g. TDK InvenSense ICM-42688-P (datasheet DS-000347): noise densities
    # 70 ug/sqrt(Hz) (accelerometer) and 0.0028 deg/s/sqrt(Hz) (gyro) over the 500 Hz Nyquist
    # band give 0.015 m/s^2 and 1.1e-3 rad/s rms per sample; rounded up to 0.02 and 0.002 (the
    # BMI088's 175 ug/sqrt(Hz) would give 0.04 m/s^2). Biases: the residual after a start-up
    # calibration; the raw datasheet offsets (+/-20 mg, +/-0.5 deg/s) are larger.
    accel_noise: float = 0.02
    accel_bias_std: float = 0.05
    gyro_noise: float = 0.002
    gyro_bias_std: float = 0.001
    base_position: bool = False
    base_position_noise: float = 5e-4
    plate_force_noise: float = 0.0
    plate_moment_noise: float = 0.0
    seed: int | None = None

    @property
    def link_step(self) -> float:
        """Link encoder quantization step [rad]."""
        return 2 * math.pi / 2**self.link_bits if self.link_bits > 0 else 0.0

    @property
    def motor_step(self) -> float:
        """Motor encoder quantization step at the joint [rad]."""
        return 2 * math.pi / (2**self.motor_bits * self.gear_ratio) if self.motor_bits > 0 else 0.0

    @classmethod
    def ideal(cls) -> SensorModel:
        """No noise, no quantization (for tests and truth checks)."""
        return cls(
            link_bits=0,
            link_noise=0.0,
            motor_bits=0,
            motor_noise=0.0,
            imu_noise=0.0,
            accel_noise=0.0,
            accel_bias_std=0.0,
            gyro_noise=0.0,
            gyro_bias_std=0.0,
        )


def quantize(x: np.ndarray | float, step: float) -> np.ndarray | float:
    """Uniform quantizer ``step * round(x / step)`` (identity for ``step = 0``)."""
    if step <= 0:
        return x
    return step * np.round(np.asarray(x) / step)


class SensorReader:
    """Draws the noisy measurements of one run from a seeded generator."""

    def __init__(self, model: SensorModel, seed: int):
        self.model = model
        s = model.seed if model.seed is not None else seed
        self.rng = np.random.default_rng(s)
        # the accelerometer and gyro draw from their own stream: the other sensors' draws (and
        # columns) are those of a log without them
        self.imu_rng = np.random.default_rng([s, _IMU_STREAM])

    def _noise(self, sigma: float, shape: tuple[int, ...] | int) -> np.ndarray:
        return self.rng.normal(0.0, sigma, shape) if sigma > 0 else np.zeros(shape)

    def link(self, q_link: np.ndarray) -> np.ndarray:
        """Link encoder angles [rad]."""
        s = self.model
        return np.asarray(quantize(q_link + self._noise(s.link_noise, q_link.shape), s.link_step))

    def motor(self, q_motor: np.ndarray) -> np.ndarray:
        """Motor encoder angles at the joint [rad]."""
        s = self.model
        return np.asarray(quantize(q_motor + self._noise(s.motor_noise, q_motor.shape), s.motor_step))

    def pitch(self, pitch: float) -> float:
        """IMU base pitch [rad]."""
        return float(pitch + self.model.imu_bias + self._noise(self.model.imu_noise, 1)[0])

    def imu(self, acc_in_imu: np.ndarray, gyro_y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Accelerometer and gyro of a whole run: ``true + bias + noise``.

        Args:
            acc_in_imu: true specific force ``(f_x, f_z)`` in the IMU frame, shape ``(N, 2)`` [m/s^2].
            gyro_y: true base angular rate about its y axis, shape ``(N,)`` [rad/s].

        Returns:
            ``(acc (N, 2) [m/s^2], gyro_y (N,) [rad/s])``. The biases (acc x, acc z, gyro y) are
            drawn first, then the white noise.
        """
        s, rng = self.model, self.imu_rng
        acc_in_imu = np.asarray(acc_in_imu, dtype=float)
        gyro_y = np.asarray(gyro_y, dtype=float)
        acc_bias = rng.normal(0.0, s.accel_bias_std, 2) if s.accel_bias_std > 0 else np.zeros(2)
        gyro_bias = float(rng.normal(0.0, s.gyro_bias_std)) if s.gyro_bias_std > 0 else 0.0
        acc_white = rng.normal(0.0, s.accel_noise, acc_in_imu.shape) if s.accel_noise > 0 else 0.0
        gyro_white = rng.normal(0.0, s.gyro_noise, gyro_y.shape) if s.gyro_noise > 0 else 0.0
        return acc_in_imu + acc_bias + acc_white, gyro_y + gyro_bias + gyro_white

    def base_position(self, xz: np.ndarray) -> np.ndarray:
        """Base ``(x, z)`` [m]."""
        return xz + self._noise(self.model.base_position_noise, 2)

    def plate(self, wrench: np.ndarray) -> np.ndarray:
        """Plate wrench ``(Fx, Fz, My)`` [N, N, N m]."""
        s = self.model
        noise = np.concatenate([self._noise(s.plate_force_noise, 2), self._noise(s.plate_moment_noise, 1)])
        return wrench + noise
