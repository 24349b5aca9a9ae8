//! COF, the categorical objective function (paper, Methods, "The categorical objective
//! function (COF)"):
//!
//! J = 1_{n} J_n + 1_{ocl} J_ocl + 1_{int} J_int, with
//! - J_n = sum_{t=0}^{T} gamma^t r_t over the measurable normal states;
//! - J_a = eta_a R(s_t, a_t, A_r) - gamma_a C(s_t, a_t, A_r) for a in {ocl, int};
//! - C = mu(1) C_res + mu(2) C_t + mu(3) C_e, with C_res = i + l (interference) or l
//!   (occlusion), C_t = t_r - t_los, C_e = e = |p_hat - p|;
//! - R_int = R_r + lambda(1) R^c + lambda(2) R^s, R_ocl = R_r + lambda_ocl(1) R^s,
//!   R^c = sum_i delta(s_i, s_i^new, A_r^(i)), R^s = t_tra * e^-, e^- = 1 - e / e_max.
//!
//! The paper's equations themselves are not in the text we have: the forms above are read off
//! its definitions, and docs/cognition.md says where we had to choose. Nothing here uses
//! ground truth: e is the stage's own prediction residual (see [`CofFrame::error_m`]).

use crate::acm::AnomalyClass;
use crate::config::CofConfig;
use shared_types::CofTerms;

/// The correction function delta(s, s_new) (paper, Methods): positive, the improvement
/// s_new - s, when the cumulative similarity after the rule's actions exceeds both the value
/// before them and theta; zero otherwise.
pub fn correction(s_before: f32, s_new: f32, theta: f32) -> f32 {
    if s_new > s_before && s_new > theta {
        s_new - s_before
    } else {
        0.0
    }
}

/// r_t estimated from the stage's own data: the semantic similarity map reward r_m of m_t
/// (the true peak v1 against the pseudo-peaks, fewer and weaker pseudo-peaks score higher):
/// r_m = v1 - (sum_{i>=2} v_i) / N, N = MAX_PEAKS. The tracking, loss and boundary rewards
/// need ground truth and are left out.
pub fn map_reward(values: &[f32]) -> f32 {
    let Some((&v1, rest)) = values.split_first() else {
        return 0.0;
    };
    let pseudo: f32 = rest.iter().filter(|v| v.is_finite()).sum();
    if !v1.is_finite() {
        return 0.0;
    }
    v1 - pseudo / shared_types::MAX_PEAKS as f32
}

/// What one frame tells the COF.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CofFrame {
    pub frame: u64,
    /// The state category in force (the anomaly being handled, else the ACM's class).
    pub category: AnomalyClass,
    /// r_t for J_n.
    pub reward: f32,
    /// e: distance between the stage's predicted target position and the observed one,
    /// or `error_unobserved_m` when the target is not observed.
    pub error_m: f32,
    /// A peak dominates this frame (the target is being tracked).
    pub tracking: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Terms {
    c_res: f32,
    c_t: f32,
    c_e: f32,
    reward: f32,
    j: f32,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Active {
    class: AnomalyClass,
    onset: u64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Closed {
    class: AnomalyClass,
    recovered: bool,
    c_t: f32,
}

/// The COF bookkeeping of one episode.
#[derive(Debug, Clone)]
pub struct Cof {
    cfg: CofConfig,
    fps: f32,
    j_n: f32,
    normal_frames: u32,
    discount: f32,
    /// i: interference instances (a distractor tracked instead of the target).
    interference_count: u32,
    /// l: instances of losing the target (every anomaly).
    loss_count: u32,
    /// sum of delta over recovered interference anomalies.
    correction_sum: f32,
    active: Option<Active>,
    closed: Option<Closed>,
    /// t_init: when tracking (re)started.
    tracking_since: Option<u64>,
    ocl: Terms,
    int: Terms,
    last: Option<AnomalyClass>,
}

impl Cof {
    pub fn new(cfg: CofConfig, fps: f32) -> Self {
        Cof {
            cfg,
            fps,
            j_n: 0.0,
            normal_frames: 0,
            discount: 1.0,
            interference_count: 0,
            loss_count: 0,
            correction_sum: 0.0,
            active: None,
            closed: None,
            tracking_since: None,
            ocl: Terms::default(),
            int: Terms::default(),
            last: None,
        }
    }

    pub fn reset(&mut self) {
        *self = Cof::new(self.cfg.clone(), self.fps);
    }

    /// An anomaly of `class` began at `onset` (the target was lost then).
    pub fn start(&mut self, class: AnomalyClass, onset: u64) {
        if !class.is_anomalous() || self.active.is_some_and(|a| a.class == class) {
            return;
        }
        self.loss_count += 1;
        if class == AnomalyClass::IntenseInterference {
            self.interference_count += 1;
        }
        self.active = Some(Active { class, onset });
        self.closed = None;
        self.tracking_since = None;
        self.last = Some(class);
    }

    /// The anomaly in progress ended at `frame`: recovered with correction `delta`, or not.
    pub fn end(&mut self, frame: u64, recovered: bool, delta: f32) {
        let Some(a) = self.active.take() else {
            return;
        };
        if recovered && a.class == AnomalyClass::IntenseInterference {
            self.correction_sum += delta;
        }
        self.closed = Some(Closed {
            class: a.class,
            recovered,
            c_t: frame.saturating_sub(a.onset) as f32 / self.fps,
        });
        self.tracking_since = recovered.then_some(frame);
    }

    /// Whether an anomaly is open.
    pub fn active_class(&self) -> Option<AnomalyClass> {
        self.active.map(|a| a.class)
    }

    fn terms(
        &self,
        class: AnomalyClass,
        c_t: f32,
        c_e: f32,
        recovered: bool,
        stability: f32,
    ) -> Terms {
        let c = &self.cfg;
        let (mu, eta, gamma) = match class {
            AnomalyClass::IntenseInterference => (c.mu_int, c.eta_int, c.gamma_int),
            _ => (c.mu_ocl, c.eta_ocl, c.gamma_ocl),
        };
        let c_res = match class {
            AnomalyClass::IntenseInterference => (self.interference_count + self.loss_count) as f32,
            _ => self.loss_count as f32,
        };
        let cost = mu[0] * c_res + mu[1] * c_t + mu[2] * c_e;
        let r_r = if recovered { c.recovery_reward } else { 0.0 };
        let reward = match class {
            AnomalyClass::IntenseInterference => {
                r_r + c.lambda_int[0] * self.correction_sum + c.lambda_int[1] * stability
            }
            _ => r_r + c.lambda_ocl * stability,
        };
        Terms {
            c_res,
            c_t,
            c_e,
            reward,
            j: eta * reward - gamma * cost,
        }
    }

    /// Advances one frame and returns the terms to publish.
    pub fn frame(&mut self, f: &CofFrame) -> CofTerms {
        // J_n: only measurable normal states contribute (data of anomalous states would
        // confuse it: paper, Results, "The training process of CEL").
        if f.category == AnomalyClass::Normal && self.normal_frames < self.cfg.horizon_frames {
            self.j_n += self.discount * f.reward;
            self.discount *= self.cfg.gamma;
            self.normal_frames += 1;
        }
        if self.active.is_none() {
            if f.tracking {
                self.tracking_since.get_or_insert(f.frame);
            } else {
                self.tracking_since = None;
            }
        }
        let e = f.error_m.max(0.0);
        if let Some(a) = self.active {
            let c_t = f.frame.saturating_sub(a.onset) as f32 / self.fps;
            let t = self.terms(a.class, c_t, e, false, 0.0);
            self.store(a.class, t);
        } else if let Some(c) = self.closed {
            let stability = match (c.recovered, self.tracking_since) {
                (true, Some(since)) => {
                    let t_tra = (f.frame.saturating_sub(since) as f32 / self.fps)
                        .min(self.cfg.stability_horizon_s);
                    let e_minus = 1.0 - (e / self.cfg.error_max_m).min(1.0);
                    t_tra * e_minus
                }
                _ => 0.0,
            };
            let t = self.terms(c.class, c.c_t, e, c.recovered, stability);
            self.store(c.class, t);
        }
        let shown = match self.last {
            Some(AnomalyClass::IntenseInterference) => self.int,
            Some(AnomalyClass::ProlongedOcclusion) => self.ocl,
            _ => Terms::default(),
        };
        CofTerms {
            j_n: self.j_n,
            j_ocl: self.ocl.j,
            j_int: self.int.j,
            c_res: shown.c_res,
            c_t: shown.c_t,
            c_e: shown.c_e,
            recovery_reward: shown.reward,
            _reserved: 0.0,
        }
    }

    fn store(&mut self, class: AnomalyClass, t: Terms) {
        match class {
            AnomalyClass::IntenseInterference => self.int = t,
            AnomalyClass::ProlongedOcclusion => self.ocl = t,
            AnomalyClass::Normal => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_correction_is_positive_only_above_both_the_old_value_and_theta() {
        assert!((correction(0.3, 0.7, 0.5) - 0.4).abs() < 1e-6);
        assert_eq!(correction(0.3, 0.45, 0.5), 0.0);
        assert_eq!(correction(0.8, 0.7, 0.5), 0.0);
    }

    #[test]
    fn j_n_is_the_discounted_sum_of_the_map_reward_over_normal_frames() {
        let cfg = CofConfig {
            gamma: 0.5,
            ..CofConfig::default()
        };
        let mut cof = Cof::new(cfg, 30.0);
        let mut last = CofTerms::default();
        for (k, category) in [
            AnomalyClass::Normal,
            AnomalyClass::ProlongedOcclusion,
            AnomalyClass::Normal,
        ]
        .into_iter()
        .enumerate()
        {
            last = cof.frame(&CofFrame {
                frame: k as u64,
                category,
                reward: 1.0,
                error_m: 0.0,
                tracking: true,
            });
        }
        // 1 + 0.5 (the anomalous frame does not count).
        assert!((last.j_n - 1.5).abs() < 1e-6, "{}", last.j_n);
    }

    #[test]
    fn an_occlusion_costs_its_loss_and_delay_and_a_recovery_earns_r_r() {
        let cfg = CofConfig::default();
        let mut cof = Cof::new(cfg.clone(), 30.0);
        cof.start(AnomalyClass::ProlongedOcclusion, 0);
        let during = cof.frame(&CofFrame {
            frame: 300,
            category: AnomalyClass::ProlongedOcclusion,
            reward: 0.0,
            error_m: cfg.error_unobserved_m,
            tracking: false,
        });
        assert_eq!(during.c_res, 1.0);
        assert!((during.c_t - 10.0).abs() < 1e-5);
        let cost = cfg.mu_ocl[0] + cfg.mu_ocl[1] * 10.0 + cfg.mu_ocl[2] * cfg.error_unobserved_m;
        assert!((during.j_ocl + cfg.gamma_ocl * cost).abs() < 1e-5);
        cof.end(330, true, 0.6);
        let after = cof.frame(&CofFrame {
            frame: 360,
            category: AnomalyClass::Normal,
            reward: 0.0,
            error_m: 0.0,
            tracking: true,
        });
        // R_ocl = R_r + lambda_ocl * t_tra * e^-, t_tra = 1 s, e^- = 1.
        assert!((after.recovery_reward - (cfg.recovery_reward + cfg.lambda_ocl)).abs() < 1e-5);
        assert!((after.c_t - 11.0).abs() < 1e-5);
    }
}
