"""The per-cycle worst-case model-mismatch bound rho (paper Sec. III.A, eqs. 10-13).

w_ID = M~(q) y + n~(q, qd) - d (eq. 10), the tilde being true minus nominal, n = c + f + g with
friction and M with the armature; equivalently tau(q, qd, y; Delta) - tau(q, qd, y; Delta_0) - d.
A bound object is built once per deployment and called every control cycle: ``phi`` returns the
enclosure [Phi_ID] of w_ID over Delta in [Delta] and d in [-d_max, d_max] (eq. 12), ``rho`` its
element-wise magnitude (eq. 11), so that rho_i >= |w_ID,i| (eq. 13).

Kinematics are point-valued, as in the interval model (shared/model/robot.py); everything that depends
on the uncertain parameters is a guaranteed enclosure with outward rounding (the exact hull also
bounds the rounding of Pinocchio's regressor). With ``velocity_noise`` delta the friction mismatch is
covered for every true velocity within +-delta of the measured one (Coulomb reversals included).
"""
from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from scipy.special import expit

from shared.core import intervals as ia
from shared.core.errors import InputError
from shared.core.intervals import _TINY, Interval, _gamma, _up
from shared.model.dynamics import pinocchio_model
from shared.model.library import GazSigmoid, ViscousCoulomb
from shared.model.robot import RobotModel, _vec6, friction_enclosure, friction_torque

_EPS = np.finfo(float).eps
_SLACK = 1.0 + 16.0 * _EPS  # covers a few roundings of a scalar bound


def _checked_disturbance(disturbance, n: int, where: str = "bounds disturbance", unit: str = "N·m") -> np.ndarray:
    try:
        d = np.broadcast_to(np.asarray(disturbance, dtype=float), (n,)).copy()
    except (TypeError, ValueError):
        raise InputError(where, f"must be a number or a list of {n} numbers ({unit}), got {disturbance!r}") from None
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise InputError(where, f"must be finite and non-negative ({unit}), got {d.tolist()}")
    return d


class _Bound:
    """Shared construction, state checks and eq. 11; subclasses define ``phi`` (eq. 12)."""

    def __init__(self, model: RobotModel, disturbance: float | np.ndarray = 0.0, velocity_noise=0.0):
        self.model = model
        self.disturbance = _checked_disturbance(disturbance, model.dof)
        self._noise = _VelocityNoise(model, _checked_disturbance(velocity_noise, model.dof, "bounds velocity_noise",
                                                                 "rad/s"))
        self._shape = (model.dof,)
        self._pm = pinocchio_model(model)
        self._data = self._pm.createData()

    def _state(self, q, qd, y):
        q, qd, y = np.asarray(q, dtype=float), np.asarray(qd, dtype=float), np.asarray(y, dtype=float)
        if q.shape != self._shape or qd.shape != self._shape or y.shape != self._shape:
            raise InputError("bounds state", f"q, qd and y must each have shape {self._shape}, "
                                             f"got {q.shape}, {qd.shape}, {y.shape}")
        return q, qd, y

    @staticmethod
    def _finite(bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) from stacked bounds, unless a non-finite state made them NaN or infinite."""
        if not math.isfinite(bounds.sum()):
            raise InputError("bounds state", "q, qd and y must be finite")
        return bounds[0], bounds[1]

    def rho(self, q, qd, y) -> np.ndarray:
        """eq. 11: rho_i = max(|lower_i|, |upper_i|) of [Phi_ID]."""
        lower, upper = self.phi(q, qd, y)
        return np.maximum(np.abs(lower), np.abs(upper))

    def nominal_and_rho(self, q, qd, y) -> tuple[np.ndarray, np.ndarray]:
        """(tau_0, rho): see ExactHull.nominal_and_rho."""
        return pin.rnea(self._pm, self._data, q, qd, y) + friction_torque(self.model, qd), self.rho(q, qd, y)


class _SigmoidMismatch:
    """A bound on |f(qd; p) - f(qd; p_0)| over the box for the sigmoid friction of Gaz et al. 2019 (part
    of f in eq. 4), f = p1·S, S = sigma(p2·(qd + p3)) - sigma(p2·p3), for all n joints (0 for joints
    with another friction model), linear in |S_0| = |S(qd; p_0)| and |qd| so that ExactHull carries it
    in two columns of its one product.

    With r_k = max |p_k - p_k0| and m_k = max |p_k| over the box: f - f_0 = (p1 - p10) S + p10 (S - S_0),
    |S| <= |S_0| + |S - S_0|, and as sigma' <= 1/4, |S - S_0| <= (|dx| + |dx_0|) / 4 with |dx| <=
    r2 |qd| + r2 m3 + m2 r3 and |dx_0| <= r2 m3 + m2 r3: |f - f_0| <= r1 |S_0| + (r1 + |p10|)·(r2 |qd| / 4
    + (r2 m3 + m2 r3) / 2). Rounding of the computed S_0 and f_0 (f_0 is the value the controller applies):
    the argument x is computed within 2.01u|x|, sigma' <= 1/4, expit(x) = 1/(1 + exp(-x)) is within
    2 eps relative (a faithful exp) or below _TINY absolute (underflow), the differences and products
    within u each; in all |error| <= p1_max·(eps·(7 + 0.52|x|) + _TINY), and ``error0 + error1·|qd|``
    is twice that (once for S_0 in the bound, once for f_0)."""

    def __init__(self, joints: np.ndarray, params, n: int):
        p0 = np.zeros((n, 3))
        p0[joints] = params.nominal
        r, m = np.zeros((n, 3)), np.zeros((n, 3))
        r[joints] = np.maximum(_up(params.box.hi - params.nominal), _up(params.nominal - params.box.lo))
        m[joints] = np.maximum(np.abs(params.box.lo), np.abs(params.box.hi))
        self.p1, self._p2, self._p3 = p0[:, 0], p0[:, 1], p0[:, 2]
        self._s0 = expit(self._p2 * self._p3)
        slack = 1.0 + 16.0 * _EPS  # the few roundings of the coefficients below
        lever = (r[:, 0] + np.abs(p0[:, 0])) * slack
        self.s_radius = _up(r[:, 0])
        self.qd_radius = _up(lever * r[:, 1] * 0.25)
        self.const = _up(lever * (r[:, 1] * m[:, 2] + m[:, 1] * r[:, 2]) * 0.5)
        p1, p2, p3 = m[:, 0], m[:, 1], m[:, 2]
        self.error0 = _up(2 * p1 * (_EPS * (7 + p2 * p3) + _TINY))
        self.error1 = _up(2 * _EPS * p1 * p2)

    def nominal(self, qd: np.ndarray, out: np.ndarray, scratch: np.ndarray) -> None:
        """S_0 at velocity ``qd``, into ``out`` (ExactHull's product makes f_0 = p10 S_0 of it)."""
        # eq. 6: f0(qd) of n0 for the sigmoid joints
        np.add(qd, self._p3, out=scratch)
        scratch *= self._p2
        expit(scratch, out=out)
        out -= self._s0


class _VelocityNoise:
    """The friction mismatch between the true velocity and the measured one: a bound on
    |f(qd_t; Delta) - f(qd; Delta)| for every Delta in the box and |qd_t - qd| <= delta (the
    measurement within ``velocity_noise_sigmas`` sigma_qd). Viscous: max|f_v| delta; Coulomb: up to
    2 max|f_c| where the sign can change (|qd| <= delta, a reversal), 0 elsewhere; sigmoid:
    max p1 · max p2 / 4 · delta (the slope of sigma is at most 1/4)."""

    def __init__(self, model: RobotModel, delta: np.ndarray):
        self.delta = delta
        self.const, self.reversal = np.zeros(model.dof), np.zeros(model.dof)
        for group in model.friction:
            mag = np.maximum(np.abs(group.params.box.lo), np.abs(group.params.box.hi))
            j = group.joints
            if group.kind == ViscousCoulomb.kind:
                self.const[j] = _up(mag[:, 0] * delta[j])
                self.reversal[j] = np.where(delta[j] > 0, _up(2.0 * mag[:, 1]), 0.0)  # delta 0: qd_t = qd
            elif group.kind == GazSigmoid.kind:
                self.const[j] = _up(_up(mag[:, 0] * mag[:, 1]) * _up(0.25 * delta[j]))

    def __call__(self, qd: np.ndarray) -> np.ndarray:
        """(n,) the bound at measured velocity ``qd``."""
        return _up(self.const + self.reversal * (np.abs(qd) <= self.delta))


class ExactHull(_Bound):
    """Default: torque is linear in the standard inertial parameters.

    w_ID is enclosed to the last bit: the product's rounding (a-priori, gamma_2K), the rounding of
    the nominal torque the controller applies (``nominal_and_rho``), and the rounding of Pinocchio's
    floating-point regressor (``regressor_error``) are all in rho."""

    def __init__(self, model: RobotModel, disturbance: float | np.ndarray = 0.0, velocity_noise=0.0):
        super().__init__(model, disturbance, velocity_noise)
        n = model.dof
        # The linear parameters p and their regressor columns W: the 10n standard inertial
        # parameters (pinocchio's regressor Y), the armature (column y_i), viscous and Coulomb
        # friction (qd_i, sign(qd_i)); then columns of nominal 0: a constant 1 (radius d_max, the
        # sigmoid's constant error bound and the velocity-noise constant), the sigmoid's error in
        # |qd_i|, the Coulomb reversal (1 where |qd_i| <= delta_i) and the regressor's rounding.
        boxes = [model.inertial.box.reshape(-1), model.armature.box]
        nominals = [model.inertial.nominal.reshape(-1), model.armature.nominal]
        self._viscous, self._sigmoid = np.zeros(0, dtype=int), None
        for group in model.friction:
            if group.kind == ViscousCoulomb.kind:
                self._viscous = group.joints
                boxes += [group.params.box[:, 0], group.params.box[:, 1]]
                nominals += [group.params.nominal[:, 0], group.params.nominal[:, 1]]
            elif group.kind == GazSigmoid.kind:
                self._sigmoid = _SigmoidMismatch(group.joints, group.params, n)
            else:
                raise InputError(f"bounds friction of joints {group.joints.tolist()}",
                                 f"no mismatch bound for friction kind {group.kind!r}")
        box = Interval(np.concatenate([b.lo for b in boxes]), np.concatenate([b.hi for b in boxes]))
        nominal = np.concatenate(nominals)
        # fl(mid - nominal) is within eps·|offset| of the exact offset: move that into the radius
        offset = box.mid - nominal
        noise = self._noise
        const = _up(_up(self.disturbance + noise.const) + _TINY)  # _TINY: underflow in the product
        rad = [_up(box.rad + _up(_EPS * np.abs(offset))), const]
        sigmoid = self._sigmoid
        if sigmoid is not None:  # columns |qd_i| and S_0,i (see _SigmoidMismatch)
            rad = [rad[0], _up(_up(const + sigmoid.error0) + sigmoid.const), _up(sigmoid.error1 + sigmoid.qd_radius),
                   sigmoid.s_radius]
        reversal = noise.reversal[self._viscous]
        rad = np.concatenate(rad + [reversal[reversal > 0], self._regressor_radius(model, box)])
        k = rad.size
        const_col = box.lo.size
        offset = np.concatenate([offset, np.zeros(k - offset.size)])
        nominal = np.concatenate([nominal, np.zeros(k - nominal.size)])
        if sigmoid is not None:  # the S_0 column's nominal p10: the product gives f_0 = p10 S_0 in tau_0
            nominal[const_col + 2 * n:const_col + 3 * n] = sigmoid.p1
        # One product [W, |W|]·[[-offset, offset, p_0], [v, v, 0]] gives (-lower, upper, W p_0) in 2K-term
        # sums with error <= g|W|·(|offset| + v) (|p_0| for the nominal torque, which w_ID is relative
        # to), g = gamma_2K: v = rad + 3g(|offset| + rad + |p_0|) covers it.
        g = 3.0 * _gamma(2 * k)
        v = _up(rad + _up(g * _up(_up(np.abs(offset) + rad) + np.abs(nominal))))
        zero = np.zeros(k)
        self._combine = np.asfortranarray(np.column_stack([  # (column-major: OpenBLAS's faster layout here)
            np.concatenate([-offset, v]), np.concatenate([offset, v]), np.concatenate([nominal, zero])]))
        # [W, |W|] stored transposed, (2K, n) row-major: W^T and |W|^T are contiguous blocks, so |W| is one
        # ufunc call without a copy (an output interleaved with its input would be copied first)
        self._WWt = np.zeros((2 * k, n))
        self._Wt, self._absWt = self._WWt[:k], self._WWt[k:]
        self._Yt = self._WWt[:10 * n]  # Pinocchio's regressor of the standard inertial parameters, transposed
        self._WW = self._WWt.T  # [W, |W|] (n, 2K), a view
        # Pinocchio's own regressor matrix (column-major (n, 10n), seen transposed): a view that every
        # computeJointTorqueRegressor call on this data refills in place (Data's members keep their size)
        self._regressor_view = self._data.jointTorqueRegressor.T
        self._out = np.empty((n, 3))  # (-lower, upper, W p_0) per joint
        self._neg_lower, self._upper, self._tau0 = self._out[:, 0], self._out[:, 1], self._out[:, 2]
        self._rho = np.empty(n)
        self._scratch = np.empty(n)
        flat = self._WWt.reshape(-1)  # W[i, c] = flat[c * n + i]
        self._flat = flat
        diagonal = lambda c: flat[c * n::n + 1][:n]  # noqa: E731 (a view: the entries of column c + i, row i)
        diagonal(const_col)[:] = 1.0
        nv = self._viscous.size
        self._armature = diagonal(10 * n)
        self._viscous_cols = (11 * n + np.arange(nv)) * n + self._viscous
        self._coulomb_cols = self._viscous_cols + nv * n
        col = const_col + n
        if sigmoid is not None:
            self._sigmoid_qd, self._sigmoid_s0 = diagonal(col), diagonal(col + n)
            col += 2 * n
        self._reversing = np.flatnonzero(reversal > 0)  # index into the viscous-Coulomb joints
        self._reversal_cols = (col + np.arange(self._reversing.size)) * n + self._viscous[self._reversing]
        self._reversal_delta = noise.delta[self._viscous[self._reversing]]
        col += self._reversing.size
        self._regressor = diagonal(col)

    def _regressor_radius(self, model: RobotModel, box: Interval) -> np.ndarray:
        """(n,) radii of the regressor's rounding column: with S(qd, y) in the column, row i of w_ID
        gains at most regressor_error(S) · sum over the inertial parameters of links j >= i of max|p|
        (row i of Y is zero before link i)."""
        n = model.dof
        mag = np.maximum(np.abs(box.lo[:10 * n]), np.abs(box.hi[:10 * n])).reshape(n, 10).sum(axis=1)
        translation = np.linalg.norm(model.placements[:, :3, 3], axis=1)
        self._reach = float(_up(np.sum(translation) * (1.0 + 4.0 * n * _EPS)))  # L >= every lever arm
        self._lever, self._sqrt_n, self._3n = float(_up(1.0 + self._reach)), math.sqrt(n), 3.0 * n
        self._gravity = float(_up(np.linalg.norm(model.gravity) * (1.0 + 4.0 * _EPS)))
        self._regressor_gamma = 8.0 * math.sqrt(6.0) * _gamma(16 * (2 * n + 4)) * (1.0 + self._reach)
        suffix = np.cumsum(mag[::-1])[::-1] * (1.0 + 2.0 * n * _EPS)  # each sum within gamma_n, rounded up
        return _up(_up(suffix) * self._regressor_gamma)

    def regressor_scale(self, qd: np.ndarray, y: np.ndarray) -> float:
        """S(qd, y) >= the 2-norm of every body-regressor column: g + (1 + L)(A + 3 Omega^2) with
        Omega >= sum |qd_k| >= |omega_j|, A >= sum |y_k| and L the summed joint offsets (every lever
        arm), so |alpha_j| <= A + Omega^2, |v_j| <= Omega L, |a_j - g| <= L (A + 3 Omega^2)."""
        # (sum |qd|)^2 <= n |qd|^2, sum |y| <= sqrt(n) |y|; 1 + 16 eps covers these few roundings (hypot: 1 ulp)
        speed = math.hypot(*qd.tolist())
        return (self._gravity + self._lever * (self._sqrt_n * math.hypot(*y.tolist()) + self._3n * speed * speed)) \
            * _SLACK

    def regressor_error(self, qd: np.ndarray, y: np.ndarray) -> float:
        """A-priori bound on |fl(Y) - Y| per entry of Pinocchio's regressor at (q, qd, y), any q.

        Y's block (i, j) is S_i^T X*_{i<-j} Y_j(v_j, a_j): a forward recursion of v, a over the links,
        the body regressor and a backward transform, each of the <= 2n + 4 spatial steps a rigid
        motion (3-term dot products of rotations that are orthogonal to within a few ulps, so errors
        are not amplified), a cross product and a sum, <= 16 roundings deep on 6-vectors of 2-norm
        <= (1 + L) S. Higham's bound gamma_{16 (2n + 4)} sqrt(6) (1 + L) S, with a factor 8 to spare,
        is checked against an 80-bit recomputation in the tests."""
        return self._regressor_gamma * self.regressor_scale(qd, y)

    def _fill(self, q, qd, y) -> np.ndarray:
        """[W, |W|] at the state, and its product (-lower, upper, tau_0) per joint."""
        # eq. 12: W (Pinocchio's regressor and the friction and rounding columns) at (q, qd, y)
        pin.computeJointTorqueRegressor(self._pm, self._data, q, qd, y)
        self._Yt[...] = self._regressor_view  # (both row-major (10n, n): a plain copy)
        self._armature[:] = y
        if self._viscous.size:
            flat, v = self._flat, qd[self._viscous]
            flat[self._viscous_cols] = v
            flat[self._coulomb_cols] = np.sign(v)
            if self._reversing.size:
                flat[self._reversal_cols] = np.abs(v[self._reversing]) <= self._reversal_delta
        if self._sigmoid is not None:
            self._sigmoid_qd[:] = qd
            self._sigmoid.nominal(qd, self._sigmoid_s0, self._scratch)
        self._regressor.fill(self.regressor_scale(qd, y))
        np.abs(self._Wt, out=self._absWt)
        return np.dot(self._WW, self._combine, out=self._out)

    def phi(self, q, qd, y) -> tuple[np.ndarray, np.ndarray]:
        """eq. 12 as an exact hull: W·(p_mid - p_0) ± |W|·p_rad over the linear parameters p
        (the sigmoid friction by its linear bound)."""
        q, qd, y = self._state(q, qd, y)
        out = self._fill(q, qd, y)
        return self._finite(np.array([-out[:, 0], out[:, 1]]))

    def nominal_and_rho(self, q, qd, y) -> tuple[np.ndarray, np.ndarray]:
        """(tau_0, rho) for finite float arrays of the right shape (the controller's hot path; a
        non-finite state gives a non-finite result, which its caller checks): tau_0 = M0(q) y + c0 +
        g0 + f(qd; p_0), the model's own friction (Coulomb's sign(qd) included; the controller adds its
        smoothing correction), and rho of eq. 11 relative to the computed tau_0. tau_0 is a view that
        the next call overwrites, and so is rho."""
        self._fill(q, qd, y)
        # eq. 11: max(|lower|, |upper|) = max(-lower, upper), as lower <= w <= upper for every w
        return self._tau0, np.maximum(self._neg_lower, self._upper, out=self._rho)


class IANEA(_Bound):
    """The paper's interval-arithmetic Newton–Euler (ref. [26]).

    Forward recursion point-valued (Pinocchio), backward recursion in interval arithmetic over the
    physical link parameters m, c, I_C (the eq. 5 boxes, see _physical_boxes), plus the armature
    and friction boxes."""

    def __init__(self, model: RobotModel, disturbance: float | np.ndarray = 0.0, velocity_noise=0.0):
        super().__init__(model, disturbance, velocity_noise)
        n = model.dof
        mass, com, inertia = _physical_boxes(model)
        self._mass = Interval(np.repeat(mass.lo, 3), np.repeat(mass.hi, 3))
        self._com3 = com
        self._com = com.reshape(-1)
        self._inertia = inertia.reshape(-1)
        self._armature = model.armature.box
        self._d = Interval(-self.disturbance, self.disturbance)
        # block-diagonal point matrices of the per-link linear maps c -> a_C and I_C -> moment
        self._acc = np.zeros((3 * n, 3 * n))
        self._mom = np.zeros((3 * n, 6 * n))
        blocks = np.arange(n)[:, None, None]
        r, c3, c6 = np.arange(3)[None, :, None], np.arange(3)[None, None, :], np.arange(6)[None, None, :]
        self._acc_idx = ((3 * blocks + r) * 3 * n + 3 * blocks + c3).reshape(-1)
        self._mom_idx = ((3 * blocks + r) * 6 * n + 6 * blocks + c6).reshape(-1)

    def _kinematics(self, q, qd, y):
        """Point forward recursion (pinocchio rnea with the nominal model, which also gives tau_0):
        per link frame omega, alpha, the origin's acceleration minus gravity, and the placement
        (R, p) of each link frame in its parent's."""
        n = self.model.dof
        tau0 = pin.rnea(self._pm, self._data, q, qd, y).copy()
        data = self._data
        kin = np.empty((n, 4, 3))
        R = np.empty((n, 3, 3))
        p = np.empty((n, 3))
        for i in range(n):
            v, a, X = data.v[i + 1], data.a_gf[i + 1], data.liMi[i + 1]
            kin[i, 0], kin[i, 1], kin[i, 2], kin[i, 3] = v.angular, v.linear, a.angular, a.linear
            R[i], p[i] = X.rotation, X.translation
        omega, alpha = kin[:, 0], kin[:, 2]
        accel = kin[:, 3] + np.cross(omega, kin[:, 1])  # the origin's (classical) acceleration - g
        return tau0, omega, alpha, accel, R, p

    def phi(self, q, qd, y) -> tuple[np.ndarray, np.ndarray]:
        """eq. 12: IANEA(q, qd, y, [Delta]) ⊖ IANEA(q, qd, y, Delta_0) ⊕ [-d, d]."""
        q, qd, y = self._state(q, qd, y)
        self._finite(np.array([q, qd, y]))  # before a NaN reaches the Interval constructor
        n = self.model.dof
        tau0, omega, alpha, accel, R, p = self._kinematics(q, qd, y)
        # Newton-Euler per link about its frame origin with interval m, c, I_C:
        # a_C = a_O + alpha x c + omega x (omega x c);  f = m a_C
        # n_O = I_C alpha + omega x (I_C omega) + c x f
        self._acc.flat[self._acc_idx] = (_skew(alpha) + _skew(omega) @ _skew(omega)).reshape(-1)
        a_com = ia.matvec(self._acc, self._com) + accel.reshape(-1)
        force = (self._mass * a_com).reshape(n, 3)
        self._mom.flat[self._mom_idx] = (_inertia_map(alpha) + _skew(omega) @ _inertia_map(omega)).reshape(-1)
        moment = ia.matvec(self._mom, self._inertia).reshape(n, 3) + ia.cross(self._com3, force)
        # backward recursion: the wrench of link i+1 moved into frame i with the point transform
        lo = np.concatenate([force.lo, moment.lo], axis=1)
        hi = np.concatenate([force.hi, moment.hi], axis=1)
        for i in range(n - 1, 0, -1):
            child = ia.matvec(_wrench_transform(R[i], p[i]), Interval._raw(lo[i], hi[i]))
            parent = Interval._raw(lo[i - 1], hi[i - 1]) + child
            lo[i - 1], hi[i - 1] = parent.lo, parent.hi
        noise = self._noise(qd)  # the true velocity within +-delta of the measured one
        tau = (Interval._raw(lo[:, 5], hi[:, 5]) + self._armature * y + friction_enclosure(self.model, qd)
               - (tau0 + friction_torque(self.model, qd)) + self._d + Interval._raw(-noise, noise))
        return self._finite(np.array([tau.lo, tau.hi]))


def _physical_boxes(model: RobotModel) -> tuple[Interval, Interval, Interval]:
    """IANEA's [Delta] per link: the eq. 5 boxes of mass (n,), CoM (n, 3) and CoM inertia
    (n, 6, INERTIA_ORDER). They enclose every link the module-level bounds allow, but not every
    point of the standard-parameter box the exact hull uses: the two bounds are enclosures of the
    same true parameters over different boxes, and neither contains the other in general."""
    return (model.mass.box, model.com.box,
            Interval(_vec6(model.inertia_com.box.lo), _vec6(model.inertia_com.box.hi)))


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices S(v) with S(v) x = v x x, stacked (k, 3, 3) (Newton-Euler in eq. 12)."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


def _inertia_map(v: np.ndarray) -> np.ndarray:
    """G(v) with I v = G(v) vec6(I) for a symmetric I, vec6 in INERTIA_ORDER, stacked (k, 3, 6): the
    inertia terms of the Newton-Euler moment (eq. 12) are linear in the interval I_C."""
    G = np.zeros(v.shape[:-1] + (3, 6))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    G[..., 0, 0], G[..., 0, 1], G[..., 0, 3] = x, y, z
    G[..., 1, 1], G[..., 1, 2], G[..., 1, 4] = x, y, z
    G[..., 2, 3], G[..., 2, 4], G[..., 2, 5] = x, y, z
    return G


def _wrench_transform(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """6x6 map of a wrench (force, moment about the origin) from a child frame to its parent: the
    backward Newton-Euler recursion of eq. 12."""
    X = np.zeros((6, 6))
    X[:3, :3] = X[3:, 3:] = R
    X[3:, :3] = _skew(p) @ R
    return X


BOUND_METHODS = {"exact": ExactHull, "ianea": IANEA}


def make_bound(model: RobotModel, method: str = "exact", disturbance=0.0, velocity_noise=0.0):
    """The rho bound of a deployment: ``method`` is a key of BOUND_METHODS; ``velocity_noise`` (rad/s,
    scalar or per joint): the friction mismatch is covered for true velocities this far from the
    measured one."""
    try:
        cls = BOUND_METHODS[method]
    except (KeyError, TypeError):
        raise InputError("bounds method", f"unknown method {method!r}; known: {sorted(BOUND_METHODS)}") from None
    return cls(model, disturbance, velocity_noise)
