"""
The plant: the robot's true dynamics integrated over one sampling period.

:class:`Plant` stands in for the four drives and the mechanism. It advances the
state X = (y, ydot) by one sampling period with the drive torques held
constant (zero-order hold), integrating eq. (1) with the classical fourth-order
Runge-Kutta method on ``substeps`` equal sub-steps (one by default).

Accuracy: at a 1 ms period one RK4 step per period stays within 1e-11 m of a
reference integration (scipy's DOP853 at rtol 1e-13, atol 1e-15) over the
default trajectory under its feedforward torques; ``test/test_plant.py`` checks
the bound of 1e-9 m per second of motion.

The plant may differ from the controller's model:

* ``payload_fraction``: extra payload on the platform, as a fraction of the
  platform's mass and inertia (0.2 is a +20 % payload);
* ``joint_friction``: viscous friction at the four drive joints [N m s/rad],
  a torque ``-joint_friction * qdot_i`` at each drive (with backlash, on the
  motor side: ``-joint_friction * thetadot_i``).

* ``backlash``: gear backlash [rad], a dead band between the motor side
  (rotor and gearbox, inertia ``rotor_inertia``, angle theta_i) and the arm
  side (angle q_i): the gear transmits
  ``k_g dz(theta_i - q_i) + c_g (thetadot_i - qdot_i)`` only while the gap is
  closed (``dz`` is the dead zone of width ``backlash``), so torque is not
  transmitted while it is open. The rotor inertia then moves from the arm to
  the motor side; the state grows by theta and thetadot (4 each), and the
  stiff gear is integrated with ``backlash_substeps`` RK4 sub-steps, each cut
  at the instants a gap closes or opens (located to 1e-10 s), so that no
  step integrates across the dead band's kinks. At the default 8 sub-steps
  the energy balance holds to ~1e-3 and the default trajectory's tracking
  error is within 1.5 % of its converged value (16 sub-steps and more agree
  to 1e-4). The encoders read the arm side (q_i): they sit after the gear,
  so a controller sees the arm, not the motor's travel across the gap.

It saturates torques at the drive limits and reports which drives saturated,
rejects non-finite or wrongly sized torques without applying anything, and
gives what the encoders would read: drive angles and velocities with seeded
Gaussian noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from redpar_ros.model import _finite_number, _solve_sym3, ModelError, RobotModel

#: [s] how far past a gear's dead-band crossing the backlash plant's cut step ends.
BACKLASH_EVENT_TOL = 1e-10
#: Crossings located per period at most; past them (a gap that chatters) the
#: sub-steps run to their end, as without location.
BACKLASH_MAX_EVENTS = 64

__all__ = ['Plant', 'StepResult', 'PlantError']


class PlantError(ValueError):
    """An input the plant refuses (nothing is applied)."""


def _real(value, name):
    """Return ``value`` as a finite float, or raise PlantError naming ``name``."""
    return _finite_number(value, name, PlantError)


def _count(value, name):
    """Return ``value`` as an int >= 1 (an integral float too), or raise PlantError."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(
            value, (int, float, np.integer, np.floating)) or not (
            np.isfinite(value) and value >= 1 and value == int(value)):
        raise PlantError(f'{name} must be an integer >= 1, got {value!r}')
    return int(value)


@dataclass
class StepResult:
    """
    What one plant step applied.

    Attributes
    ----------
    applied : (4,) ndarray [N m]
        Torques applied after saturation.
    saturated : (4,) ndarray of bool
        Drives whose command exceeded the limit.

    """

    applied: np.ndarray
    saturated: np.ndarray


class Plant:
    """
    The simulated robot: true dynamics, saturation, encoders with noise.

    Parameters
    ----------
    model : RobotModel
        The nominal robot; the plant's own dynamics add the payload below.
    dt : float [s]
        Sampling period (zero-order hold of the torques).
    noise_std_m : float [m]
        Measurement noise expressed at the arm tips: the drive angles get noise
        of standard deviation ``noise_std_m / l1`` [rad].
    noise_std_rad : float [rad], optional
        Drive angle noise; overrides ``noise_std_m``.
    noise_std_rad_s : float [rad/s], optional
        Extra white noise on the drive velocities. By default (None) the
        velocity reading carries the noise a drive that differences its noisy
        angle readings would see: ``(n_k - n_{k-1}) / dt`` with ``n_k`` the
        angle noise of reading k (std ``sqrt(2) noise_std_rad / dt``,
        correlated with the angle noise).
    seed : int
        Seed of the noise generator (runs are reproducible).
    payload_fraction : float
        Extra platform mass and inertia as a fraction of the nominal ones.
    joint_friction : float [N m s/rad]
        Viscous friction coefficient at each drive joint.
    substeps : int
        RK4 sub-steps per sampling period.
    backlash : float [rad]
        Total gear backlash (dead band width) of each drive; 0 disables it.
    gear_stiffness : float [N m/rad]
        Gear mesh stiffness once the gap is closed.
    gear_damping : float [N m s/rad]
        Gear mesh damping once the gap is closed.
    backlash_substeps : int
        RK4 sub-steps per period when backlash is on.

    """

    def __init__(self, model: RobotModel, dt=0.001, noise_std_m=0.0, noise_std_rad=None,
                 noise_std_rad_s=None, seed=0, payload_fraction=0.0, joint_friction=0.0,
                 substeps=1, backlash=0.0, gear_stiffness=20000.0, gear_damping=5.0,
                 backlash_substeps=8):
        dt = _real(dt, 'dt')
        if not dt > 0.0:
            raise PlantError(f'dt must be a positive period in s, got {dt!r}')
        payload_fraction = _real(payload_fraction, 'payload_fraction')
        if not payload_fraction > -1.0:
            raise PlantError(f'payload_fraction must be > -1, got {payload_fraction!r}')
        joint_friction = _real(joint_friction, 'joint_friction')
        if not joint_friction >= 0.0:
            raise PlantError(f'joint_friction must be >= 0 N m s/rad, got {joint_friction!r}')
        substeps = _count(substeps, 'substeps')
        for name, val in (('noise_std_m', noise_std_m), ('noise_std_rad', noise_std_rad),
                          ('noise_std_rad_s', noise_std_rad_s)):
            if val is not None and not _real(val, name) >= 0.0:
                raise PlantError(f'{name} must be >= 0, got {val!r}')
        for name, val in (('backlash', backlash), ('gear_stiffness', gear_stiffness),
                          ('gear_damping', gear_damping)):
            if not _real(val, name) >= 0.0:
                raise PlantError(f'{name} must be >= 0, got {val!r}')
        self.backlash = float(backlash)
        self.gear_stiffness = float(gear_stiffness)
        self.gear_damping = float(gear_damping)
        self.backlash_substeps = _count(backlash_substeps, 'backlash_substeps')
        self.nominal = model
        self.model = model.with_payload(payload_fraction * model.m_E,
                                        payload_fraction * model.I_E)
        if self.backlash > 0.0:
            # The rotor is on the motor side of the gear: take it off the arm.
            self.motor_inertia = model.J_r
            if self.motor_inertia <= 0.0:
                raise PlantError('backlash needs a rotor_inertia > 0 on the motor side')
            self.arm_model = self.model.with_rotor_inertia(0.0)
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.payload_fraction = float(payload_fraction)
        self.joint_friction = float(joint_friction)
        self.torque_limit = model.torque_limit.copy()
        self.noise_std_rad = (float(noise_std_rad) if noise_std_rad is not None
                              else float(noise_std_m) / model.l1)
        self.noise_std_rad_s = None if noise_std_rad_s is None else float(noise_std_rad_s)
        self.seed = seed
        try:
            self._rng = np.random.default_rng(seed)
        except (TypeError, ValueError):
            raise PlantError(f'seed must be an integer >= 0 (or None), got {seed!r}') from None
        self._last_noise = None
        self._t0 = 0.0
        self.time = 0.0
        self.steps = 0
        self._y = list(model.home_pose)
        self._yd = [0.0, 0.0, 0.0]
        if self.backlash > 0.0:  # at rest at the home pose, as reset() puts it
            self._th, self._thd = self._motor_side(self._y, self._yd)
        self.last_applied = np.zeros(4)

    # ----------------------------------------------------------------- state
    def reset(self, pose, velocity=(0.0, 0.0, 0.0), time=0.0):
        """
        Put the platform at ``pose`` (3,) [m, m, rad] with ``velocity`` (3,), at ``time`` [s].

        Raises
        ------
        PlantError, ModelError
            For a pose, velocity or time that is not finite or of the wrong shape
            (PlantError), or a pose the robot cannot take (SingularPoseError); the
            plant is not changed.

        """
        pose = np.asarray(pose, float)
        velocity = np.asarray(velocity, float)
        if pose.shape != (3,) or velocity.shape != (3,):
            raise PlantError('pose and velocity must have shape (3,)')
        if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(velocity))):
            raise PlantError('pose and velocity must be finite')
        time = _real(time, 'time')
        self.model.drive_angles(pose)  # raises for an unreachable pose
        y, yd = [float(v) for v in pose], [float(v) for v in velocity]
        if self.backlash > 0.0:
            self._th, self._thd = self._motor_side(y, yd)
        self._y, self._yd = y, yd
        self._t0 = time
        self.time = self._t0
        self.steps = 0
        self._rng = np.random.default_rng(self.seed)
        self._last_noise = None
        self.last_applied = np.zeros(4)

    def _motor_side(self, y, yd):
        """Motor angles and velocities (4 floats each) at the arms': centred in the gap."""
        q, J = self.model._fast_kin(y)
        return list(q), [j[0] * yd[0] + j[1] * yd[1] + j[2] * yd[2] for j in J]

    def snapshot(self):
        """
        Everything a step and :meth:`encoders` change, for :meth:`restore`.

        An opaque tuple (positions, velocities, the drives' motor side with
        backlash, time, step count, last torque, the noise generator's state):
        cheap (~2 us), so that a step can be computed ahead and undone
        (:meth:`redpar_ros.loop.PlantLoop.prepare`).
        """
        return (self._y, self._yd, getattr(self, '_th', None), getattr(self, '_thd', None),
                self.time, self.steps, self.last_applied, self._last_noise,
                self._rng.bit_generator.state)

    def restore(self, snap):
        """Put the plant back to a :meth:`snapshot` (bit for bit, noise stream included)."""
        (self._y, self._yd, th, thd, self.time, self.steps, self.last_applied,
         self._last_noise, rng) = snap
        if th is not None:
            self._th, self._thd = th, thd
        self._rng.bit_generator.state = rng

    @property
    def pose(self):
        """Return the true platform pose as an array (3,) [m, m, rad]."""
        return np.array(self._y)

    @property
    def velocity(self):
        """Return the true platform velocity as an array (3,) [m/s, m/s, rad/s]."""
        return np.array(self._yd)

    @property
    def state(self):
        """Return the true state X = (y, ydot) (6,)."""
        return np.array(self._y + self._yd)

    # ------------------------------------------------------------- dynamics
    def _accel(self, y, yd, u):
        """Platform acceleration under torques u, with drive friction."""
        model = self.model
        if self.joint_friction == 0.0:
            return model._fast_accel(y, yd, u)
        Jq, Mv, h, G = model._fast_terms(y, yd)
        b = self.joint_friction
        r = [G[0] - h[0], G[1] - h[1], G[2] - h[2]]
        for i in range(4):
            j = Jq[i]
            ui = u[i] - b * (j[0] * yd[0] + j[1] * yd[1] + j[2] * yd[2])
            r[0] += j[0] * ui
            r[1] += j[1] * ui
            r[2] += j[2] * ui
        return _solve_sym3(Mv, r[0], r[1], r[2])

    def saturate(self, torque):
        """
        Validate and clip a torque command (4,) [N m] to the drive limits.

        Returns
        -------
        StepResult
            The torques that would be applied and the saturated drives.

        Raises
        ------
        PlantError
            For a non-finite or wrongly sized command.

        """
        u = np.asarray(torque)
        if u.dtype.kind not in 'fiu':  # (a float array passes as it is: the hot path)
            raise PlantError(f'torque must be 4 numbers [N m], got {torque!r}')
        u = u.astype(float, copy=False)
        if u.shape != (4,):
            raise PlantError(f'torque must have shape (4,), got {u.shape}')
        if not np.isfinite(u).all():
            raise PlantError(f'torque must be finite, got {u.tolist()}')
        lim = self.torque_limit
        # np.clip's values, without its overhead (~1.7 against 0.6 us)
        applied = np.minimum(np.maximum(u, -lim), lim)
        return StepResult(applied, np.abs(u) > lim)

    def step(self, torque):
        """
        Advance one sampling period with ``torque`` (4,) [N m] held constant.

        Non-finite or wrongly sized torques raise :class:`PlantError` and leave
        the state untouched. Torques beyond the limit are clipped and reported
        in the result.
        """
        res = self.saturate(torque)
        u = res.applied.tolist()
        if self.backlash > 0.0:
            self._step_backlash(u)
        else:
            self._y, self._yd = self._rk4(u)
        self.steps += 1
        self.time = self._t0 + self.steps * self.dt
        self.last_applied = res.applied
        return res

    def _rk4(self, u):
        """
        Return (pose, velocity) after one period under ``u`` (4 floats [N m]), lists of 3.

        ``substeps`` classical RK4 steps on X = (y, ydot), the torques held (zero-order
        hold); in C where the model has it (the same floats), else in Python. Leaving the
        workspace raises :class:`PlantError` (the state is not changed).
        """
        h = self.dt / self.substeps
        c = self.model._c
        if c is not None:  # the loop below in C, the same floats (model: _dynamics)
            r = c.rk4(self._y, self._yd, u, h, self.substeps, self.joint_friction)
            if r is not None:
                return r
            # outside the workspace: the Python loop raises the named error
        y, yd = self._y, self._yd
        acc = self._accel
        try:
            for _ in range(self.substeps):
                a1 = acc(y, yd, u)
                y2 = [y[i] + 0.5 * h * yd[i] for i in range(3)]
                v2 = [yd[i] + 0.5 * h * a1[i] for i in range(3)]
                a2 = acc(y2, v2, u)
                y3 = [y[i] + 0.5 * h * v2[i] for i in range(3)]
                v3 = [yd[i] + 0.5 * h * a2[i] for i in range(3)]
                a3 = acc(y3, v3, u)
                y4 = [y[i] + h * v3[i] for i in range(3)]
                v4 = [yd[i] + h * a3[i] for i in range(3)]
                a4 = acc(y4, v4, u)
                y = [y[i] + h / 6.0 * (yd[i] + 2.0 * v2[i] + 2.0 * v3[i] + v4[i])
                     for i in range(3)]
                yd = [yd[i] + h / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i])
                      for i in range(3)]
        except ModelError as exc:
            raise PlantError(f'the plant left the workspace at t = {self.time:.4f} s: {exc}') \
                from exc
        return y, yd

    def _gaps(self, x):
        """Motor minus arm angle (4 floats) [rad] of each drive in the state x (14,)."""
        q, _ = self.arm_model._fast_kin(x[0:3])
        return [th - qi for th, qi in zip(x[6:10], q)]

    def _regions(self, gaps):
        """
        Each drive's side of its dead band (4 of -1, 0, +1) for its gap (4,) [rad].

        +1: the gap closed with the motor ahead (gap > backlash / 2), -1: closed
        the other way, 0: open.
        """
        half = 0.5 * self.backlash
        return [1 if g > half else -1 if g < -half else 0 for g in gaps]

    def _backlash_rates(self, x, u, regions):
        """
        Time derivative of (y, ydot, theta, thetadot) (14,) with the gear dead band.

        ``regions`` (4 of -1, 0, +1, :meth:`_regions`) says which law each gear
        follows: its spring and damper (+1, -1) or no torque (0). They are held
        over an RK4 step (each law extended past its boundary), so that a step
        never integrates across a kink: :meth:`_step_backlash` stops at each
        boundary crossing instead.
        """
        y, yd, th, thd = x[0:3], x[3:6], x[6:10], x[10:14]
        q, J = self.arm_model._fast_kin(y)
        half = 0.5 * self.backlash
        k, c = self.gear_stiffness, self.gear_damping
        tau = [0.0, 0.0, 0.0, 0.0]
        for i in range(4):
            r = regions[i]
            if r:
                qd = J[i][0] * yd[0] + J[i][1] * yd[1] + J[i][2] * yd[2]
                tau[i] = k * (th[i] - q[i] - r * half) + c * (thd[i] - qd)
        acc = self._accel_model(self.arm_model, y, yd, tau)
        Jm = self.motor_inertia
        b = self.joint_friction
        thdd = [(u[i] - tau[i] - b * thd[i]) / Jm for i in range(4)]
        return list(yd) + list(acc) + list(thd) + thdd

    def _accel_model(self, model, y, yd, u):
        """Arm-side acceleration of ``model`` under gear torques u (no drive friction)."""
        return model._fast_accel(y, yd, u)

    def _rk4_backlash(self, x, u, h, regions):
        """One classical RK4 step of length h [s] from x (14,), the gears' laws held."""
        f = self._backlash_rates
        k1 = f(x, u, regions)
        k2 = f([a + 0.5 * h * b for a, b in zip(x, k1)], u, regions)
        k3 = f([a + 0.5 * h * b for a, b in zip(x, k2)], u, regions)
        k4 = f([a + h * b for a, b in zip(x, k3)], u, regions)
        return [a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]

    def _step_backlash(self, u):
        """
        One period of the two-inertia drives with backlash: RK4 sub-steps, events located.

        ``backlash_substeps`` RK4 steps of ``dt / backlash_substeps``, each with the
        gears' laws of its start held (:meth:`_backlash_rates`). A step at whose end
        a gear is on another side of its dead band (a gap closed or opened) is cut
        back to that crossing (:meth:`_crossing`), and the period goes on from
        there under the new law: a fixed step across the kink (the damper's torque
        jumps when a gap closes) made the energy balance err by ~1 % at 8
        sub-steps, and the tracking error converge erratically with the step.
        """
        x = self._y + self._yd + self._th + self._thd
        h_nom = self.dt / self.backlash_substeps
        left = self.dt
        step, gaps, regions = self._rk4_backlash, self._gaps, self._regions
        events = 0
        try:
            g0 = gaps(x)
            while left > 1e-9 * h_nom:
                h = min(h_nom, left)
                r0 = regions(g0)
                x1 = step(x, u, h, r0)
                g1 = gaps(x1)
                if events < BACKLASH_MAX_EVENTS and regions(g1) != r0:
                    events += 1
                    h, x1, g1 = self._crossing(x, u, r0, g0, h, x1, g1)
                x, g0, left = x1, g1, left - h
        except ModelError as exc:
            raise PlantError(f'the plant left the workspace at t = {self.time:.4f} s: {exc}') \
                from exc
        self._y, self._yd, self._th, self._thd = x[0:3], x[3:6], x[6:10], x[10:14]

    def _crossing(self, x, u, r0, g0, h, x1, g1):
        """
        Cut an RK4 step from x that ends with a gear on another side of its dead band.

        Returns (tau [s], x(tau), its gaps): the step of length tau that ends at most
        :data:`BACKLASH_EVENT_TOL` past the first crossing, found by the Illinois
        method on the crossing drive's gap (x(tau) is an RK4 step of length tau under
        the laws ``r0``; its gaps are g0 at 0, g1 at h).
        """
        half, tol = 0.5 * self.backlash, BACKLASH_EVENT_TOL
        step, gaps, regions = self._rk4_backlash, self._gaps, self._regions
        lo, g_lo = 0.0, g0  # r0 holds at lo; at h a gear has crossed
        i = b = None
        f_lo = f_hi = 0.0
        kept = 0
        for _ in range(100):  # (~5 steps a crossing; the bound only guards a chatter)
            if h - lo <= tol:
                break
            if i is None:  # the drive whose crossing [lo, h] brackets, and its boundary
                r1 = regions(g1)
                i = next(j for j in range(4) if r1[j] != r0[j])
                b = (r0[i] or r1[i]) * half
                f_lo, f_hi, kept = g_lo[i] - b, g1[i] - b, 0
            tau = (lo * f_hi - h * f_lo) / (f_hi - f_lo) if f_hi != f_lo else 0.5 * (lo + h)
            tau = min(max(tau, lo + 0.5 * tol), h - 0.5 * tol)
            xt = step(x, u, tau, r0)
            gt = gaps(xt)
            rt = regions(gt)
            if rt == r0:
                lo, g_lo, f_lo = tau, gt, gt[i] - b
                if kept == -1:
                    f_hi *= 0.5  # Illinois: the same end kept twice
                kept = -1
            else:
                h, x1, g1 = tau, xt, gt
                if rt[i] == r0[i]:
                    i = None  # another gear crossed first: bracket its crossing instead
                    continue
                f_hi = gt[i] - b
                if kept == 1:
                    f_lo *= 0.5
                kept = 1
        return h, x1, g1

    def gear_gap(self):
        """Motor minus arm angle (4,) [rad] of each drive (zero without backlash)."""
        if self.backlash <= 0.0:
            return np.zeros(4)
        q, _ = self.arm_model._fast_kin(self._y)
        return np.array(self._th) - np.array(q)

    # ------------------------------------------------------------- encoders
    def encoders(self):
        """
        Return what the four drive encoders read now.

        Returns
        -------
        q : (4,) ndarray [rad]
            Drive angles, with noise of std ``noise_std_rad``.
        qdot : (4,) ndarray [rad/s]
            Drive velocities: the difference of the angle noise over one
            period, or white noise of std ``noise_std_rad_s`` when given.

        """
        qs, J = self.model._fast_kin(self._y)
        q = np.array(qs)
        yd = self._yd
        qd = np.array([j[0] * yd[0] + j[1] * yd[1] + j[2] * yd[2] for j in J])
        if self.noise_std_rad > 0.0:
            noise = self._rng.normal(0.0, self.noise_std_rad, 4)
            q = q + noise
            if self.noise_std_rad_s is None:
                if self._last_noise is not None:
                    qd = qd + (noise - self._last_noise) / self.dt
                self._last_noise = noise
        if self.noise_std_rad_s is not None and self.noise_std_rad_s > 0.0:
            qd = qd + self._rng.normal(0.0, self.noise_std_rad_s, 4)
        return q, qd
