//! Closed-form fits of seed Eqs. (6), (9), (11) by variable projection, in the flight frame.
//!
//! Eqs. (6) and (11) share one shape once the known linear term is moved to the data side
//! (`y = x` or `y = z - c_z3 t`): `y = a ln(t + b) + c`, with `a` (and `c` when free) linear and `b`
//! inside the logarithm, `t + b > 0` for every observed t. For a given b the linear parameters have a
//! closed form; b is found by Gauss-Newton on the projected objective (Kaufman's variable projection),
//! in `u = ln(b + t_min)`, the log-distance from the singularity, where the sharp optimum near the
//! singularity is well scaled. Cold fits bracket it on a log-spaced grid first (a coarse grid in b
//! itself locks onto wrong minima); warm fits start from the previous optimum.
//! Eq. (9) with c_y2 fixed is linear.
//!
//! Curves are stored as `y(t) = y0 + a ln(1 + t/b)` (y0 the value at t = 0): the same function as
//! `a ln(t + b) + c` with `c = y0 - a ln b`, without the cancellation between two large terms.
use nalgebra::{Matrix3, Vector3};

/// One fitted log curve `y(t) = y0 + a ln(1 + t / b)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogCurve {
    pub a: f64,
    pub b: f64,
    pub y0: f64,
}

impl LogCurve {
    #[inline]
    pub fn eval(&self, t: f64) -> f64 {
        self.y0 + self.a * (t / self.b).ln_1p()
    }
    /// dy/dt.
    #[inline]
    pub fn slope(&self, t: f64) -> f64 {
        self.a / (t + self.b)
    }
    /// The seed constant outside the logarithm: `c = y0 - a ln b`.
    pub fn c(&self) -> f64 {
        self.y0 - self.a * self.b.ln()
    }
}

/// Result of a log fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogFit {
    pub curve: LogCurve,
    /// Residual sum of squares over the fitted points.
    pub rss: f64,
    /// Gauss-Newton converged (rather than stopping at its cap or a bound of the search).
    pub converged: bool,
    /// For the error correction: d(prediction at t)/dc for a fixed-c fit is
    /// `1 - [ln(t+b), a/(t+b)] . sens`, where `sens = (J^T J)^-1 J^T 1` at the optimum.
    pub sens: [f64; 2],
}

impl LogFit {
    /// d y(t) / d c of a fixed-c fit (linearised at the optimum): how a change of the MLP constant moves
    /// the extrapolation to time t.
    pub fn dpred_dc(&self, t: f64) -> f64 {
        let lt = (t + self.curve.b).ln();
        1.0 - (lt * self.sens[0] + self.curve.a / (t + self.curve.b) * self.sens[1])
    }
}

/// Why a fit failed (mapped to `PredictError` by the caller).
#[derive(Debug, Clone, PartialEq)]
pub enum FitError {
    TooFewPoints(usize),
    NonFinite,
}

/// Log-distance range of the search, in multiples of the time span: b + t_min in [1e-9, 1e6] span.
const U_LO: f64 = -20.723_265_836_946_41; // ln 1e-9
const U_HI: f64 = 13.815_510_557_964_274; // ln 1e6
/// Cold bracketing grid: b + t_min = span * 10^(k/3), k = -18..=12.
const GRID_LO: i32 = -18;
const GRID_HI: i32 = 12;
const GN_MAX_ITER: u32 = 40;
/// Recheck: a cold candidate this close (in u) to the warm optimum is taken to lie in its valley.
const SAME_BASIN: f64 = 0.3;
/// Points the cold bracketing scan uses at least (see `LogProblem::scan_stride`).
const SCAN_POINTS: usize = 20;
const GN_WARM_MAX_ITER: u32 = 12;

/// Sums of one evaluation at a given b.
#[derive(Debug, Clone, Copy, Default)]
struct Eval {
    a: f64,
    /// Constant of the linear fit: `c` (fixed mode: the given c) in the `a ln(t+b) + c` form is not
    /// used here; `y0` is the value at t = 0.
    y0: f64,
    rss: f64,
    /// Gauss-Newton step in b.
    step_b: f64,
    sens: [f64; 2],
    /// Fixed mode only: offset of the free fit `y - c = alpha + a' L` at this b. Where it is zero the
    /// fixed-c and free fits coincide: its roots mark the fixed-c valleys that are too sharp for the grid
    /// (with c fixed, `a = (y(0) - c) / ln b` has a pole at b = 1).
    alpha_free: f64,
    /// Decrease of rss the full Gauss-Newton step predicts: `(psi^T r)^2 / (psi^T P_perp psi)`. In the
    /// flat valleys where a and b are strongly correlated GN crawls along b while the curve no longer
    /// changes; this measures what matters (the fit), not b.
    gain: f64,
    /// Sum of squares of the data about the fixed part (the rounding floor of `rss` is ~1e-16 of it).
    scale: f64,
}

/// The data of one log fit: times (flight frame), values, and the fixed constant if any.
pub struct LogProblem<'a> {
    pub t: &'a [f64],
    pub y: &'a [f64],
    /// `Some(c)`: fit `y = a ln(t + b) + c` with c given (the MLP constant). `None`: c free too.
    pub fixed_c: Option<f64>,
}

impl LogProblem<'_> {
    fn t_min(&self) -> f64 {
        self.t[0]
    }
    fn span(&self) -> f64 {
        self.t[self.t.len() - 1] - self.t[0]
    }

    /// Linear parameters, residual and Gauss-Newton step at `b`.
    fn eval(&self, b: f64) -> Eval {
        self.eval_strided(b, 1)
    }

    /// Like [`eval`](Self::eval) on every `stride`-th point only (the cold search's bracketing scan).
    fn eval_strided(&self, b: f64, stride: usize) -> Eval {
        let pts = self.t.iter().zip(self.y);
        if stride <= 1 {
            // The common case, without the stepping adapter in the hot loop.
            self.eval_on(b, pts, self.t.len() as f64)
        } else {
            let n = self.t.len().div_ceil(stride) as f64;
            self.eval_on(b, pts.step_by(stride), n)
        }
    }

    /// [`eval`](Self::eval) on the `n` points `pts` yields.
    fn eval_on<'p>(&self, b: f64, pts: impl Iterator<Item = (&'p f64, &'p f64)>, n: f64) -> Eval {
        match self.fixed_c {
            Some(c) => {
                // y - c = a L, L = ln(t + b); psi = dL/db = 1/(t + b).
                let (mut sll, mut sly, mut syy, mut spl, mut spp, mut spy, mut sl, mut sp, mut sy) =
                    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
                for (&t, &y) in pts {
                    let yc = y - c;
                    let tb = t + b;
                    let l = tb.ln();
                    let p = 1.0 / tb;
                    sll += l * l;
                    sly += l * yc;
                    syy += yc * yc;
                    spl += p * l;
                    spp += p * p;
                    spy += p * yc;
                    sl += l;
                    sp += p;
                    sy += yc;
                }
                if sll <= f64::MIN_POSITIVE {
                    return Eval {
                        a: 0.0,
                        y0: c,
                        rss: syy,
                        step_b: 0.0,
                        sens: [0.0, 0.0],
                        alpha_free: 0.0,
                        gain: 0.0,
                        scale: 0.0,
                    };
                }
                let a = sly / sll;
                let rss = (syy - a * sly).max(0.0);
                // Kaufman: db = psi^T r / (a psi^T P_perp psi).
                let ptr = spy - a * spl;
                let pp = spp - spl * spl / sll;
                let step_b = if a != 0.0 && pp > 0.0 {
                    ptr / (a * pp)
                } else {
                    0.0
                };
                // sens = (J^T J)^-1 J^T 1, J = [L, a psi].
                let (j11, j12, j22) = (sll, a * spl, a * a * spp);
                let (g1, g2) = (sl, a * sp);
                let det = j11 * j22 - j12 * j12;
                let sens = if det.abs() > f64::MIN_POSITIVE && det.is_finite() {
                    [(j22 * g1 - j12 * g2) / det, (j11 * g2 - j12 * g1) / det]
                } else {
                    [0.0, 0.0]
                };
                let var_l = sll - sl * sl / n;
                let alpha_free = if var_l > 0.0 {
                    let a_free = (sly - sl * sy / n) / var_l;
                    (sy - a_free * sl) / n
                } else {
                    0.0
                };
                Eval {
                    a,
                    y0: c + a * b.ln(),
                    rss,
                    step_b,
                    sens,
                    alpha_free,
                    gain: if pp > 0.0 { ptr * ptr / pp } else { 0.0 },
                    scale: syy,
                }
            }
            None => {
                // y = y0 + a L', L' = ln(1 + t/b); psi' = dL'/db = 1/(t+b) - 1/b = -t / (b (t + b)).
                let (mut sl, mut sll, mut sly, mut sy, mut syy, mut sp, mut spp, mut spl, mut spy) =
                    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
                for (&t, &y) in pts {
                    let l = (t / b).ln_1p();
                    let p = -t / (b * (t + b));
                    sl += l;
                    sll += l * l;
                    sly += l * y;
                    sy += y;
                    syy += y * y;
                    sp += p;
                    spp += p * p;
                    spl += p * l;
                    spy += p * y;
                }
                let var_l = sll - sl * sl / n;
                let cov_ly = sly - sl * sy / n;
                let var_y = (syy - sy * sy / n).max(0.0);
                if var_l <= f64::MIN_POSITIVE {
                    return Eval {
                        a: 0.0,
                        y0: sy / n,
                        rss: var_y,
                        step_b: 0.0,
                        sens: [0.0, 0.0],
                        alpha_free: 0.0,
                        gain: 0.0,
                        scale: 0.0,
                    };
                }
                let a = cov_ly / var_l;
                let y0 = (sy - a * sl) / n;
                let rss = (var_y - a * cov_ly).max(0.0);
                let cov_pl = spl - sp * sl / n;
                let var_p = spp - sp * sp / n;
                let cov_py = spy - sp * sy / n;
                let ptr = cov_py - a * cov_pl;
                let pp = var_p - cov_pl * cov_pl / var_l;
                let step_b = if a != 0.0 && pp > 0.0 {
                    ptr / (a * pp)
                } else {
                    0.0
                };
                Eval {
                    a,
                    y0,
                    rss,
                    step_b,
                    sens: [0.0, 0.0],
                    alpha_free: 0.0,
                    gain: if pp > 0.0 { ptr * ptr / pp } else { 0.0 },
                    scale: var_y,
                }
            }
        }
    }

    fn b_of(&self, u: f64) -> f64 {
        -self.t_min() + self.span() * u.exp()
    }
    fn u_of(&self, b: f64) -> f64 {
        ((b + self.t_min()) / self.span()).ln()
    }

    /// Gauss-Newton in u from `u0`; returns (u, eval, converged). Reaching the upper bound of u (the
    /// linear-motion limit, b -> infinity) counts as converged; the lower bound (the singularity) not.
    fn gauss_newton(&self, u0: f64, max_iter: u32) -> (f64, Eval, bool) {
        let mut u = u0.clamp(U_LO, U_HI);
        let mut e = self.eval(self.b_of(u));
        for _ in 0..max_iter {
            // db/du = b + t_min = span e^u.
            let du_full = e.step_b / (self.span() * u.exp());
            if !du_full.is_finite() {
                return (u, e, false);
            }
            if du_full.abs() < 1e-10 || e.gain <= 1e-10 * e.rss + 1e-13 * e.scale + 1e-30 {
                return (u, e, true);
            }
            if (u >= U_HI && du_full > 0.0) || (u <= U_LO && du_full < 0.0) {
                return (u, e, u >= U_HI);
            }
            let mut du = du_full.clamp(-2.0, 2.0);
            let mut accepted = false;
            for _ in 0..40 {
                let un = (u + du).clamp(U_LO, U_HI);
                let en = self.eval(self.b_of(un));
                if en.rss <= e.rss {
                    // No measurable decrease from a full step: the optimum to rounding.
                    let stalled = e.rss - en.rss <= 1e-12 * e.rss && du == du_full.clamp(-2.0, 2.0);
                    u = un;
                    e = en;
                    accepted = true;
                    if stalled {
                        return (u, e, true);
                    }
                    break;
                }
                du *= 0.5;
            }
            if !accepted {
                // The Gauss-Newton direction descends; no decrease left means we sit at the optimum to
                // rounding.
                return (u, e, true);
            }
        }
        let conv = (e.step_b / (self.span() * u.exp())).abs() < 1e-6
            || e.gain <= 1e-6 * e.rss + 1e-12 * e.scale + 1e-30;
        (u, e, conv)
    }

    /// Stride of the cold search's bracketing scan: about `SCAN_POINTS` points (all of them below twice
    /// that). The scan only brackets the optima, on a grid a factor 10^(1/3) apart in b + t_min: a
    /// thinned but evenly spread sample of a smooth flight has the same valleys, and Gauss-Newton
    /// polishes every candidate on all points. Point-evaluations on the bench flight (seed-mlp): the
    /// recheck update at 64 points 6475 (all points) -> 3347, at 200 points (150-point window)
    /// 14896 -> 5318, a cold prediction at 60 points 5222 -> 3474. 20 passes every predictor test,
    /// warm==cold included; fewer points risk thinning a sharp valley out of the scan.
    fn scan_stride(&self) -> usize {
        (self.t.len() / SCAN_POINTS).max(1)
    }

    /// Cold start: the best of the log-spaced grid in u and, with c fixed, of the refined roots of
    /// `alpha_free` between grid points, each polished by Gauss-Newton.
    fn cold(&self) -> (f64, Eval, bool) {
        self.cold_beside(None)
    }

    /// Like [`cold`](Self::cold), given an already polished optimum `known` (a recheck's warm fit): a
    /// candidate closer than [`SAME_BASIN`] to it in u is not polished again (it would descend into
    /// the same valley: the grid is 0.77 apart in u), and `known` competes with the others.
    fn cold_beside(&self, known: Option<(f64, Eval, bool)>) -> (f64, Eval, bool) {
        let mut best_u = 0.0;
        let mut best_rss = f64::INFINITY;
        let mut prev: Option<(f64, f64)> = None;
        let mut roots = [f64::NAN; 4];
        let mut nroots = 0;
        let stride = self.scan_stride();
        for k in GRID_LO..=GRID_HI {
            let u = (k as f64 / 3.0) * std::f64::consts::LN_10;
            let e = self.eval_strided(self.b_of(u), stride);
            if e.rss < best_rss {
                best_rss = e.rss;
                best_u = u;
            }
            if self.fixed_c.is_some() {
                if let Some((pu, pa)) = prev
                    && pa.signum() != e.alpha_free.signum()
                    && nroots < roots.len()
                {
                    roots[nroots] = self.alpha_root(pu, pa, u, e.alpha_free, stride);
                    nroots += 1;
                }
                prev = Some((u, e.alpha_free));
            }
        }
        let mut best = known;
        for &r in std::iter::once(&best_u).chain(&roots[..nroots]) {
            if known.is_some_and(|k| (k.0 - r).abs() < SAME_BASIN) {
                continue;
            }
            let cand = self.gauss_newton(r, GN_MAX_ITER);
            if best.is_none_or(|b| cand.1.rss < b.1.rss) {
                best = Some(cand);
            }
        }
        // Some: either `known` was given, or the loop polished at least `best_u`.
        best.unwrap_or_else(|| self.gauss_newton(best_u, GN_MAX_ITER))
    }

    /// Root of `alpha_free(u)` between u0 and u1 (opposite signs): Illinois regula falsi.
    fn alpha_root(&self, mut u0: f64, mut a0: f64, mut u1: f64, mut a1: f64, stride: usize) -> f64 {
        let mut side = 0;
        // A rough root suffices: Gauss-Newton polishes from it.
        for _ in 0..12 {
            let um = if a0 != a1 {
                u0 - a0 * (u1 - u0) / (a1 - a0)
            } else {
                0.5 * (u0 + u1)
            };
            let um = if um > u0.min(u1) && um < u0.max(u1) {
                um
            } else {
                0.5 * (u0 + u1)
            };
            let am = self.eval_strided(self.b_of(um), stride).alpha_free;
            if am == 0.0 || (u1 - u0).abs() < 1e-4 {
                return um;
            }
            if am.signum() == a0.signum() {
                u0 = um;
                a0 = am;
                if side == 1 {
                    a1 *= 0.5;
                }
                side = 1;
            } else {
                u1 = um;
                a1 = am;
                if side == -1 {
                    a0 *= 0.5;
                }
                side = -1;
            }
        }
        0.5 * (u0 + u1)
    }

    /// Fits the curve. `warm_b`: a previous optimum (already moved to this time origin), if any.
    pub fn solve(&self, warm_b: Option<f64>) -> Result<LogFit, FitError> {
        self.solve_checked(warm_b, false)
    }

    /// Like [`solve`](Self::solve); with `recheck` a warm start is also compared with a cold search and
    /// the better kept (a warm start can follow a valley that stops being the best one).
    pub fn solve_checked(&self, warm_b: Option<f64>, recheck: bool) -> Result<LogFit, FitError> {
        // With a cold search allowed there is always a fit (or an error).
        self.solve_inner(warm_b, recheck, true)?
            .ok_or(FitError::NonFinite)
    }

    /// Like [`solve`](Self::solve), but `Ok(None)` instead of a cold search when the warm start does
    /// not converge (or there is none) and `allow_cold` is false.
    pub fn solve_warm(
        &self,
        warm_b: Option<f64>,
        allow_cold: bool,
    ) -> Result<Option<LogFit>, FitError> {
        self.solve_inner(warm_b, false, allow_cold)
    }

    fn solve_inner(
        &self,
        warm_b: Option<f64>,
        recheck: bool,
        allow_cold: bool,
    ) -> Result<Option<LogFit>, FitError> {
        let n = self.t.len();
        let need = if self.fixed_c.is_some() { 2 } else { 3 };
        if n < need + 1 || self.span() <= 0.0 || !self.span().is_finite() {
            return Err(FitError::TooFewPoints(n));
        }
        let mut result = None;
        if let Some(b) = warm_b.filter(|b| b.is_finite() && *b + self.t_min() > 0.0) {
            let (u, e, conv) = self.gauss_newton(self.u_of(b), GN_WARM_MAX_ITER);
            if conv {
                result = Some((u, e, conv));
            }
        }
        let (u, e, conv) = match result {
            Some(r) if !recheck => r,
            Some(r) => self.cold_beside(Some(r)),
            None if !allow_cold => return Ok(None),
            None => self.cold(),
        };
        let b = self.b_of(u);
        let fit = LogFit {
            curve: LogCurve {
                a: e.a,
                b,
                y0: e.y0,
            },
            rss: e.rss,
            converged: conv,
            sens: e.sens,
        };
        if [fit.curve.a, fit.curve.b, fit.curve.y0, fit.rss]
            .iter()
            .all(|v| v.is_finite())
            && b > 0.0
        {
            Ok(Some(fit))
        } else {
            Err(FitError::NonFinite)
        }
    }
}

/// Seed Eq. (9) with c_y2 fixed: `y = c_y1 exp(c_y2 t) + c_y3 t + c_y4`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpCurve {
    pub c_y1: f64,
    pub c_y2: f64,
    pub c_y3: f64,
    pub c_y4: f64,
    /// y(0) = c_y1 + c_y4, kept separately: evaluating `y0 + c_y1 (exp(c_y2 t) - 1) + c_y3 t` avoids
    /// the cancellation of two large constants when exp(c_y2 t) is nearly linear.
    pub y0: f64,
}

impl ExpCurve {
    #[inline]
    pub fn eval(&self, t: f64) -> f64 {
        self.y0 + self.c_y1 * (self.c_y2 * t).exp_m1() + self.c_y3 * t
    }
}

/// Result of the Eq. (9) fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpFit {
    pub curve: ExpCurve,
    pub rss: f64,
    /// For a fixed-c_y4 fit: the solution's response to c_y4, `(c_y1, c_y3)` per unit c_y4.
    pub sens: [f64; 2],
}

impl ExpFit {
    /// d y(t) / d c_y4 of a fixed-c_y4 fit (exact: the fit is linear).
    pub fn dpred_dc(&self, t: f64) -> f64 {
        1.0 + self.sens[0] * (self.curve.c_y2 * t).exp() + self.sens[1] * t
    }
}

/// Fits Eq. (9) with `c_y2` given, and `c_y4` given (`Some`, the MLP constant) or free.
/// `t`, `y`: flight-frame times and lateral coordinates.
pub fn fit_exp(t: &[f64], y: &[f64], c_y2: f64, fixed_c: Option<f64>) -> Result<ExpFit, FitError> {
    let n = t.len();
    match fixed_c {
        Some(c) => {
            let em1: Vec<f64> = t.iter().map(|&ti| (c_y2 * ti).exp_m1()).collect();
            fit_exp_fixed(t, &em1, y, c_y2, c)
        }
        None => {
            if n < 4 {
                return Err(FitError::TooFewPoints(n));
            }
            // Basis {1, s, q}: s = t/T, q = Q/T^2, Q = 2 (exp(c t) - 1 - c t) / c^2 (~ t^2): well
            // conditioned even where exp(c t) is nearly linear over the observed span.
            let span = (t[n - 1] - t[0]).abs().max(f64::MIN_POSITIVE);
            let q_of = |ti: f64| {
                let x = c_y2 * ti;
                2.0 * (x.exp_m1() - x) / (c_y2 * c_y2) / (span * span)
            };
            let mut m = Matrix3::<f64>::zeros();
            let mut r = Vector3::<f64>::zeros();
            for (&ti, &yi) in t.iter().zip(y) {
                let v = Vector3::new(1.0, ti / span, q_of(ti));
                m += v * v.transpose();
                r += v * yi;
            }
            let chol = m.cholesky().ok_or(FitError::NonFinite)?;
            let beta = chol.solve(&r);
            let gamma = 2.0 * beta[2] / (span * span * c_y2 * c_y2);
            let curve = ExpCurve {
                c_y1: gamma,
                c_y2,
                c_y3: beta[1] / span - gamma * c_y2,
                c_y4: beta[0] - gamma,
                y0: beta[0],
            };
            let rss = t
                .iter()
                .zip(y)
                .map(|(&ti, &yi)| (yi - curve.eval(ti)).powi(2))
                .sum::<f64>();
            finite_exp(ExpFit {
                curve,
                rss,
                sens: [0.0, 0.0],
            })
        }
    }
}

/// Eq. (9) with `c_y2` and `c_y4 = c` given, with `em1[i] = exp(c_y2 t[i]) - 1` precomputed (a
/// streaming update fits this several times on the same times: one `exp_m1` per point per update).
pub fn fit_exp_fixed(
    t: &[f64],
    em1: &[f64],
    y: &[f64],
    c_y2: f64,
    c: f64,
) -> Result<ExpFit, FitError> {
    let n = t.len().min(em1.len()).min(y.len());
    if n < 2 {
        return Err(FitError::TooFewPoints(n));
    }
    let (t, em1, y) = (&t[..n], &em1[..n], &y[..n]);
    let (mut see, mut set, mut stt, mut sey, mut sty, mut se, mut st) =
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for ((&ti, &mi), &yi) in t.iter().zip(em1).zip(y) {
        let e = mi + 1.0;
        let yc = yi - c;
        see += e * e;
        set += e * ti;
        stt += ti * ti;
        sey += e * yc;
        sty += ti * yc;
        se += e;
        st += ti;
    }
    let det = see * stt - set * set;
    if !(det.is_finite() && det > 1e-14 * see * stt) {
        return Err(FitError::NonFinite);
    }
    let c1 = (stt * sey - set * sty) / det;
    let c3 = (see * sty - set * sey) / det;
    // Response to c: the right-hand side changes by -(se, st) per unit c.
    let s1 = -(stt * se - set * st) / det;
    let s3 = -(see * st - set * se) / det;
    let curve = ExpCurve {
        c_y1: c1,
        c_y2,
        c_y3: c3,
        c_y4: c,
        y0: c1 + c,
    };
    let rss = t
        .iter()
        .zip(em1)
        .zip(y)
        .map(|((&ti, &mi), &yi)| (yi - (curve.y0 + c1 * mi + c3 * ti)).powi(2))
        .sum::<f64>();
    finite_exp(ExpFit {
        curve,
        rss,
        sens: [s1, s3],
    })
}

fn finite_exp(f: ExpFit) -> Result<ExpFit, FitError> {
    let c = f.curve;
    if [c.c_y1, c.c_y3, c.c_y4, f.rss]
        .iter()
        .all(|v| v.is_finite())
    {
        Ok(f)
    } else {
        Err(FitError::NonFinite)
    }
}
