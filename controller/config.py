"""Configuration dataclasses of the controller library (no logic beyond defaults).

Units: SI (m, s, rad, N, N m), pixels for image quantities.  Defaults are the paper's Sec. IV.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

VARIANTS = ("paper", "paper-noadapt", "ibvs-calibrated", "robust", "partitioned", "ibvs-calibrated-points",
            "paper-points", "paper-points-noadapt")
#: the variants that servo several feature points (targets.points_d; step_points)
POINT_VARIANTS = ("partitioned", "ibvs-calibrated-points", "paper-points", "paper-points-noadapt")
#: the variants whose theta0 is the stacked Theta of all points (controller/paper_points.py)
STACKED_VARIANTS = ("paper-points", "paper-points-noadapt")


def _diag(*v):
    return field(default_factory=lambda: np.diag(np.array(v, float)))


@dataclass
class VehicleModel:
    """Plant constants known to the controller (paper eqs. 1-4, Sec. IV).

    m : kg; g : m/s^2; I : (3, 3) kg m^2; P : (3, 3) m (eq. 4, docs/model.md reading
    [[l1, 0, -l3], [0, l1, 0], [0, 0, l2]]); c1 : N m / N and c2 : N m (main-rotor reaction
    torque linearised at hover, ``Q(u) = cQ u^1.5 + DQ``).
    """

    m: float = 4.5
    g: float = 9.81
    I: np.ndarray = _diag(0.17, 0.15, 0.1)
    l1: float = 0.232
    l2: float = 0.735
    l3: float = 0.0567
    cQ: float = 0.00445
    DQ: float = 0.63
    P: np.ndarray | None = None
    c1: float | None = None
    c2: float | None = None

    def __post_init__(self):
        self.I = np.asarray(self.I, float)
        if self.P is None:
            self.P = np.array([[self.l1, 0.0, -self.l3], [0.0, self.l1, 0.0], [0.0, 0.0, self.l2]])
        self.P = np.asarray(self.P, float)
        mg = self.m * self.g
        if self.c1 is None:
            self.c1 = 1.5 * self.cQ * math.sqrt(mg)
        if self.c2 is None:
            self.c2 = self.cQ * mg ** 1.5 + self.DQ - self.c1 * mg


@dataclass
class Targets:
    """Set points: z_bar (m, NED, so -55 is 55 m up), psi_bar (rad), y_d (2,) px; points_d
    (n, 2) px or None: the desired image of n ground points (variant "partitioned", whose
    z_bar / psi_bar are then only the starting targets the image moves)."""

    z_bar: float = -55.0
    psi_bar: float = 0.0
    y_d: np.ndarray = field(default_factory=lambda: np.array([382.0, 280.0]))
    points_d: np.ndarray | None = None

    def __post_init__(self):
        self.y_d = np.asarray(self.y_d, float)
        if self.points_d is not None:
            self.points_d = np.asarray(self.points_d, float).reshape(-1, 2)


@dataclass
class Gains:
    """Gains of eqs. 31, 32, 36, 37 (paper Sec. IV values).

    K1, K2, K5 : (2, 2); k3, k4 scalars; alpha1, beta1 of U1 (eq. 36).
    K1_rate, K2_rate : (2, 2) image gains of the rate-mode law (image term moved one stage
    earlier, into Y_d and the desired yaw rate; not in the paper, see backstepping.py).  Measured
    with an ideal 20 rad/s rate loop, true camera: K1_rate = 2e-6 (= K1) loses the feature within
    1 s (the A5/A4 columns feed the camera rotation back positively, one integrator closer than
    in torque mode); 1e-6 converges slowly (1.07 px at 60 s); 3e-7 reaches 23 px.  For rate mode
    the robust variant is the recommended law.
    """

    K1: np.ndarray = _diag(2e-6, 2e-6)
    K2: np.ndarray = _diag(2e-8, 2e-8)
    k3: float = 10.0
    k4: float = 2e8
    K5: np.ndarray = _diag(1.5e-3, 1.5e-3)
    alpha1: float = 1.0
    beta1: float = 1e-4
    K1_rate: np.ndarray = _diag(1e-6, 1e-6)
    K2_rate: np.ndarray = _diag(1e-8, 1e-8)


@dataclass
class EstimatorOptions:
    """Resolutions of what eq. 37 leaves open (docs/model.md, "Estimator gaps and resolutions").

    n_params : 38 (paper, n33 = 1, affine forms) | 39 (all entries, exactly linear, scale free).
    lambda_mode : "scalar" (Lambda = lam * I) | "per_parameter" (Lambda^-1 = gamma *
        diag(theta0^2 + (floor_rel * |theta0|_rms)^2), i.e. relative adaptation rates).
    u2 : "none" | "det_barrier" (U2 = rho * D0 / det(A_p A_p^T), D0 its value at the first step;
        rho = 1e-8 gives kappa(0) = k4 |dU2| ~ 1.5 with the paper scenario and k4 = 2e8).
    image_policy : "first" (the first n_images, one every image_period s from the first call)
        | "sliding" (the latest n_images, same period).
    integrator : "implicit" (the stiff e_j term sum W^T K5 W theta integrated implicitly;
        explicit Euler of the rest) | "euler" (explicit Euler of all of eq. 37).
    learning : "none" (default: eq. 37 as above, the paper) | "structured" | "ls".  Not "none":
        a learning estimator replaces eq. 37 (also inside the robust variant, where it needs
        ``RobustOptions.adapt = False``): every ``learn_period`` s with the feature in view the
        regressor W_j (eq. 35, (2, 39)) of the measurement is added to a batch least-squares
        problem sum_j |W_j theta|^2 / learn_sigma^2 + |theta - theta0|^2 over a Gaussian prior
        (std learn_prior_rel * (|theta0_i| + floor_rel * rms of its block)), solved by
        ``learn_iters`` Gauss-Newton steps per sample (controller/estimator.py, Learner), and
        theta-hat follows the solution with time constant ``learn_tau_s``.  "structured" solves
        for N (n33 fixed) and the feature x (14 unknowns) with theta = the products of eq. 7;
        "ls" for the 38 entries of theta directly (the linear problem of eq. 35: from level
        flight nearly rank-deficient, kept for comparison).  The U1 / U2 terms of eqs. 31-32
        are off with it (kappa = 0, as the paper's U1 underflows anyway).
    learn_period : s, one regressor sample every learn_period s (10 Hz by default).
    learn_sigma : px m, standard deviation of e_j = cz y - N p (depth times pixel noise; the
        FMU's pixel is exact, so small: 1 px m trusts the data far more than the prior).
    learn_prior_rel : relative standard deviation of the prior at theta0 (0.3: "30 % off").
    learn_average : the sample's regressor is the mean W_j of every measurement since the last
        sample (as exact as one W_j, since each e_k(theta_true) = 0, and it averages the pixel
        noise over learn_period / period measurements); False: the W_j of the sampling instant.
    learn_iters : Gauss-Newton iterations per sample (each with step halving).
    learn_max_step : trust region of one iteration, in prior standard deviations (the norm of
        the step divided by the prior's std): without it the first, poorly informed samples can
        throw the bilinear "structured" problem into a wrong basin (measured on synthetic
        fixed-height samples: 57.6 deg, feature at the vehicle's height); inf = plain Gauss-Newton.
    learn_restart_s : s, every learn_restart_s the problem is also solved afresh from theta0
        (``learn_restart_iters`` iterations, same trust region) with all the samples so far, and
        that solution replaces the running one when its cost is lower (0 = never): the running
        solution, two iterations per sample, can drift into a wrong basin (measured at +-50 %
        per-component errors: 3 of 10 draws end at 63-76 deg without it).
    learn_tau_s : s, time constant with which theta-hat follows the least-squares solution
        (0: it jumps to it at each sample).
    """

    n_params: int = 38
    lambda_mode: str = "scalar"
    lam: float = 1e3
    gamma: float = 1e-2
    floor_rel: float = 1e-2
    u2: str = "none"
    u2_rho: float = 1e-8
    image_policy: str = "first"
    n_images: int = 19
    image_period: float = 0.5
    integrator: str = "implicit"
    learning: str = "none"
    learn_period: float = 0.1
    learn_sigma: float = 1.0
    learn_prior_rel: float = 0.3
    learn_average: bool = True
    learn_iters: int = 2
    learn_max_step: float = 0.5
    learn_restart_s: float = 1.0
    learn_restart_iters: int = 30
    learn_tau_s: float = 1.0


@dataclass
class RobustOptions:
    """Options of the robust variant (controller/robust.py).

    k_img : 1/s image-to-velocity gain; v_max : m/s speed cap of the reference;
    filter_w : rad/s corner of the third-order reference filter; derotate : use the virtual
    level camera; adapt : run the eq. 37 estimator (per-parameter Lambda) inside the variant.
    image_integral_s : s, integral time T_i of a PI image loop, r = -k G (e + (1/T_i) int e dt)
        (0 = off, proportional only): removes the constant image offset a biased velocity
        estimate leaves (e = b / (k * m per px)); the integral stops while the reference is
        saturated at v_max (anti-windup).
    derotate_track_s : s, time constant tau of the reference tilt the de-rotation is relative to
        (0 = off: relative to level): a first-order low-pass of the measured roll and pitch, so a
        constant attitude-estimate bias does not move the fixed point off y = y_d, while tilting
        faster than tau is still de-rotated.
    bias_gate_px : px, both act only while the virtual image error is below this (the final
        approach, where the vehicle is nearly at rest and level): the transient neither winds the
        integral up nor moves the tilt reference.
    learn_jacobian : learn the image loop's 2x2 Jacobian B (virtual pixel rate per yaw-frame
        horizontal velocity, px/m) on line by recursive least squares from the measured velocity
        and the virtual pixel, starting from theta-hat's A_t / cz_hat, and servo with it:
        r = -k B^-1 e (controller/robust.py, learn_jacobian).  The loop gain then tends to k
        whatever the camera error, along the directions the vehicle moved.
    jacobian_window_s : s, window of one RLS sample (dy over the window vs int v dt).
    jacobian_forget_s : s, time constant of the RLS forgetting (lambda = exp(-window / forget)).
    jacobian_p0 : 1/m^2, initial RLS covariance (times I): how far the first samples move B.
    jacobian_min_move_m : m, a window is used only if the vehicle moved at least this far.
    """

    k_img: float = 0.15
    v_max: float = 2.0
    filter_w: float = 1.0
    derotate: bool = True
    adapt: bool = False
    image_integral_s: float = 0.0
    derotate_track_s: float = 0.0
    bias_gate_px: float = 5.0
    learn_jacobian: bool = True
    jacobian_window_s: float = 0.1
    jacobian_forget_s: float = 10.0
    jacobian_p0: float = 50.0
    jacobian_min_move_m: float = 0.02


@dataclass
class PartitionedOptions:
    """Outer loops of the variant "partitioned" (controller/partitioned.py).

    k_psi, k_z : 1/s, gains of the yaw and height targets on the fitted rotation and log-scale.
    yaw_rate_max : rad/s and climb_rate_max : m/s, bounds of the targets' rates.
    height_hat_m : m, the guess of the camera's height above the points that scales the height
        loop (its fixed point does not depend on it).
    """

    k_psi: float = 0.2
    k_z: float = 0.15
    yaw_rate_max: float = 0.05
    climb_rate_max: float = 0.5
    height_hat_m: float = 40.0


@dataclass
class ControllerConfig:
    """Everything `controller.make_controller` needs.

    variant : one of VARIANTS.
    theta0 : (38,) or (39,) initial estimate theta_hat(0) (the scenario builds it; see
        scenario_camera.initial_theta).  Ignored by "ibvs-calibrated".  STACKED_VARIANTS: the
        stacked Theta of the n points, (27 n + 11,) or (27 n + 12,) (camera_model, "Several
        points"; scenario_camera.initial_theta_points).
    true_camera : scenario_camera.Camera, ONLY for "ibvs-calibrated" and "ibvs-calibrated-points"
        (make_controller refuses it for every other variant, so no other controller can see the
        true camera).
    mode : "torque" (paper: u'' and tau) | "rate" (body-rate set point + thrust for autopilots).
    """

    variant: str = "paper"
    theta0: np.ndarray | None = None
    true_camera: object | None = None
    vehicle: VehicleModel = field(default_factory=VehicleModel)
    targets: Targets = field(default_factory=Targets)
    gains: Gains = field(default_factory=Gains)
    estimator: EstimatorOptions = field(default_factory=EstimatorOptions)
    robust: RobustOptions = field(default_factory=RobustOptions)
    partitioned: PartitionedOptions = field(default_factory=PartitionedOptions)
    mode: str = "torque"
