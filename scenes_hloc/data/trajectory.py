"""Smooth camera trajectories: a closed loop through the room with wandering gaze.

A trajectory is a continuous function of time (in frames), so poses between frames exist too
(motion blur integrates over them) and the loop's floor plan does not depend on how many frames
are taken (obstacles are placed clear of the whole loop).
"""
import numpy as np

_LOOP_SAMPLES = 4096


def look_rotation(yaw, pitch, roll):
    """World-to-camera rotations [N, 3, 3] (world z up; camera x right, y down, z forward)."""
    forward = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(forward, right)
    # Roll turns the image plane about the optical axis.
    cos, sin = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, down = cos * right + sin * down, cos * down - sin * right
    return np.stack([right, down, forward], axis=1)


class SmoothSignal:
    """A zero-mean sum of sinusoids with periods around ``period`` frames, peak |value| <= amplitude."""

    def __init__(self, rng, amplitude, period, components=3):
        self.amplitude = amplitude
        self.periods = period * rng.uniform(0.6, 1.6, size=components)
        self.phases = rng.uniform(0, 2 * np.pi, size=components)

    def __call__(self, time):
        time = np.asarray(time, dtype=np.float64)[..., None]
        waves = np.sin(2 * np.pi * time / self.periods + self.phases)
        return self.amplitude * waves.mean(-1)


class LoopTrajectory:
    """Camera centre on a wobbly ellipse around the room centre, gaze biased towards the inside."""

    def __init__(self, rng, room_size, conf):
        length, width, _ = room_size
        margin = conf["wall_margin"]
        radii = np.array([length / 2 - margin, width / 2 - margin]) * rng.uniform(*conf["loop_radius"], size=2)
        phi = np.linspace(0, 2 * np.pi, _LOOP_SAMPLES, endpoint=False)
        wobble = 1 + sum(rng.uniform(-0.12, 0.12) * np.cos(k * phi + rng.uniform(0, 2 * np.pi)) for k in (2, 3))
        ellipse = (wobble * radii[:, None]).T * np.stack([np.cos(phi), np.sin(phi)], -1)
        loop = np.array([length / 2, width / 2]) + ellipse
        self.loop_xy = np.clip(loop, margin, [length - margin, width - margin])
        segment = np.linalg.norm(np.roll(self.loop_xy, -1, axis=0) - self.loop_xy, axis=1)
        self.arc = np.concatenate([[0], np.cumsum(segment)])
        self.start = rng.uniform(0, self.arc[-1])
        # Travelling counter-clockwise, the room's inside is on the left (+yaw).
        self.direction = 1 if rng.random() < 0.5 else -1
        self.step = conf["step"]
        self.inward = np.deg2rad(conf["inward_deg"]) * self.direction
        self.height = (np.mean(conf["height"]), SmoothSignal(rng, np.ptp(conf["height"]) / 2, conf["height_period"]))
        self.yaw = SmoothSignal(rng, np.deg2rad(conf["yaw_sway_deg"]), conf["sway_period"])
        self.pitch = (np.deg2rad(conf["pitch_deg"]),
                      SmoothSignal(rng, np.deg2rad(conf["pitch_sway_deg"]), conf["sway_period"]))
        self.roll = SmoothSignal(rng, np.deg2rad(conf["roll_deg"]), conf["sway_period"])
        self.shake = [SmoothSignal(rng, amplitude, conf["shake_period"])
                      for amplitude in [conf["shake_m"]] * 3 + [np.deg2rad(conf["shake_deg"])] * 3]

    def _position_xy(self, time):
        s = np.mod(self.start + self.direction * self.step * time, self.arc[-1])
        closed = np.vstack([self.loop_xy, self.loop_xy[:1]])
        return np.stack([np.interp(s, self.arc, closed[:, 0]), np.interp(s, self.arc, closed[:, 1])], -1)

    def poses(self, time):
        """World-to-camera R [N, 3, 3] and t [N, 3] at (possibly fractional) frame times."""
        time = np.asarray(time, dtype=np.float64)
        xy = self._position_xy(time)
        ahead = self._position_xy(time + 0.5) - self._position_xy(time - 0.5)
        heading = np.arctan2(ahead[:, 1], ahead[:, 0])
        shake = [signal(time) for signal in self.shake]
        height = self.height[0] + self.height[1](time)
        centre = np.stack([xy[:, 0] + shake[0], xy[:, 1] + shake[1], height + shake[2]], -1)
        R = look_rotation(heading + self.inward + self.yaw(time) + shake[3],
                          self.pitch[0] + self.pitch[1](time) + shake[4],
                          self.roll(time) + shake[5])
        t = -np.einsum("nij,nj->ni", R, centre)
        return R, t
