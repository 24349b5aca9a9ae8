//! Run metrics: episode outcomes (SR, RPL as DESIGN.md defines them) and latencies from the
//! traces the simulator reads off each action.

use shared_types::{action_outcome, episode_status, StageId, Truth};
use std::collections::BTreeMap;

/// One finished (or aborted) episode.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EpisodeResult {
    pub episode: u32,
    pub seed: u64,
    pub status: String,
    pub success: bool,
    pub steps: u32,
    pub path_length: f64,
    pub straight_line: f64,
    /// Path length / straight line, for successful episodes.
    pub rpl: Option<f64>,
    pub deadline_misses: u32,
    pub rejected_actions: u32,
    pub wall_s: f64,
    /// Frames of this episode in which the target was not tracked, by cause.
    pub lost_causes: crate::lost::LostCauses,
}

impl EpisodeResult {
    /// The result an episode's final truth message reports.
    pub fn from_final_truth(t: &Truth, seed: u64, wall_s: f64) -> Self {
        let success = t.episode_status == episode_status::SUCCESS;
        let path = t.path_length as f64;
        let straight = t.straight_line as f64;
        EpisodeResult {
            episode: t.header.episode,
            seed,
            status: episode_status::name(t.episode_status).to_string(),
            success,
            steps: t.step,
            path_length: path,
            straight_line: straight,
            rpl: (success && straight > 0.0).then(|| path / straight),
            deadline_misses: t.deadline_misses,
            rejected_actions: t.rejected_actions,
            wall_s,
            lost_causes: Default::default(),
        }
    }

    /// An episode that ended without a final report (simulator lost, timeout, interrupt).
    pub fn aborted(episode: u32, seed: u64, why: &str, wall_s: f64) -> Self {
        EpisodeResult {
            episode,
            seed,
            status: format!("aborted: {why}"),
            success: false,
            steps: 0,
            path_length: 0.0,
            straight_line: 0.0,
            rpl: None,
            deadline_misses: 0,
            rejected_actions: 0,
            wall_s,
            lost_causes: Default::default(),
        }
    }
}

/// Percentile summary of a latency series, in the unit named by the field.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Percentiles {
    pub count: usize,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

/// Nearest-rank percentiles of `values` (ns), reported in `scale` units (1e3 = us, 1e6 = ms).
pub fn percentiles(values: &[u64], scale: f64) -> Percentiles {
    if values.is_empty() {
        return Percentiles::default();
    }
    let mut v = values.to_vec();
    v.sort_unstable();
    let at = |q: f64| {
        let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
        v[rank - 1] as f64 / scale
    };
    Percentiles {
        count: v.len(),
        p50: at(0.50),
        p90: at(0.90),
        p99: at(0.99),
        p999: at(0.999),
        max: *v.last().unwrap_or(&0) as f64 / scale,
    }
}

/// Counts of `values` in `bins` bins of `width` (same unit), from 0; the last bin is open.
pub fn histogram(values: &[u64], width: f64, bins: usize) -> Vec<u64> {
    let mut out = vec![0u64; bins];
    if bins == 0 || width <= 0.0 {
        return out;
    }
    for &v in values {
        let i = ((v as f64 / width) as usize).min(bins - 1);
        out[i] += 1;
    }
    out
}

/// Mean and sample standard deviation.
pub fn mean_sd(values: &[f64]) -> (Option<f64>, Option<f64>) {
    if values.is_empty() {
        return (None, None);
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let sd = if values.len() > 1 {
        Some((values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt())
    } else {
        Some(0.0)
    };
    (Some(mean), sd)
}

/// Latency and delivery counts gathered from truth messages.
#[derive(Debug, Default)]
pub struct LatencyStats {
    /// Capture to the simulator taking the action, ns.
    pub e2e_ns: Vec<u64>,
    /// (from stage, to stage) -> hop latency samples, ns.
    pub hops: BTreeMap<(u32, u32), Vec<u64>>,
    /// stage -> time between its receive and send stamps, ns.
    pub stage_ns: BTreeMap<u32, Vec<u64>>,
    pub applied: u64,
    pub missed: u64,
    pub rejected: u64,
}

impl LatencyStats {
    /// Takes the action outcome a truth message carries.
    pub fn record(&mut self, t: &Truth) {
        let a = &t.last_action;
        match a.outcome {
            action_outcome::APPLIED => {
                self.applied += 1;
                self.e2e_ns.push(a.received_ns.saturating_sub(a.capture_ns));
                let stamps = a.trace.stamps();
                for (from, to, ns) in a.trace.hops() {
                    self.hops.entry((from, to)).or_default().push(ns);
                }
                if let Some(last) = stamps.last() {
                    // The closing hop: last stage -> simulator.
                    self.hops
                        .entry((last.stage, StageId::Simulator as u32))
                        .or_default()
                        .push(a.received_ns.saturating_sub(last.send_ns));
                }
                for s in stamps {
                    self.stage_ns
                        .entry(s.stage)
                        .or_default()
                        .push(s.send_ns.saturating_sub(s.recv_ns));
                }
            }
            action_outcome::MISSED => self.missed += 1,
            action_outcome::REJECTED => self.rejected += 1,
            _ => {}
        }
    }
}

/// Display name of a stage id on the wire.
pub fn stage_name(id: u32) -> String {
    StageId::from_u32(id)
        .map(|s| s.name().to_string())
        .unwrap_or_else(|| format!("stage-{id}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_nearest_rank() {
        let v: Vec<u64> = (1..=100).collect();
        let p = percentiles(&v, 1.0);
        assert_eq!((p.p50, p.p90, p.p99, p.max), (50.0, 90.0, 99.0, 100.0));
        assert_eq!(percentiles(&[], 1.0).count, 0);
    }

    #[test]
    fn mean_and_sample_sd() {
        let (m, sd) = mean_sd(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]);
        assert_eq!(m, Some(5.0));
        assert!((sd.unwrap() - 2.138).abs() < 1e-3);
    }
}
