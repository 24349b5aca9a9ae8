//! Mode-switch timing (DESIGN.md, Time): for every anomaly, the frame of its onset (truth), of
//! its recognition (ACM: the decision switches to anomaly mode), of the first rule action the
//! simulator applied, and of its recovery (AEM reports recovered) - in frames and ms.

use crate::lost::{lost_cause, LostCauses, TruthView};
use shared_types::{aem, anomaly, mode};
use std::collections::BTreeMap;

/// What the supervisor saw of one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FrameRecord {
    pub capture_ns: u64,
    /// The decision's mode and AEM status, if the decision was seen.
    pub decision_mode: Option<u8>,
    pub decision_aem: Option<u8>,
    /// Source of the action the simulator applied for this frame, if it applied one.
    pub applied_source: Option<u8>,
    /// What truth says of the frame (anomaly class, tracked, where the target is), if truth
    /// was seen.
    pub truth: Option<TruthView>,
    /// The memory's leading peak as the decision carries it (m_t's first peak, block units).
    pub lead: Option<(f32, f32)>,
}

/// The timing of one anomaly.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Switch {
    pub episode: u32,
    pub class: u8,
    pub onset_frame: u64,
    /// The decision was already in anomaly mode at the onset (handling an earlier anomaly, or
    /// the ACM saw it coming): no recognition latency is measured for it.
    pub already_in_anomaly_mode: bool,
    pub recognised_frame: Option<u64>,
    pub first_rule_action_frame: Option<u64>,
    pub recovered_frame: Option<u64>,
    /// The first frame after the anomaly (by truth) in which the target is tracked again, by
    /// truth: whatever the agent did (rules, network or luck), it got the target back. `None`:
    /// the episode ended first (usually "target lost").
    pub reacquired_frame: Option<u64>,
    /// Onset to recognition, and onset to recovery, in ms (capture clock).
    pub recognition_ms: Option<f64>,
    pub recovery_ms: Option<f64>,
}

/// A recognition counts for an anomaly only while truth says it lasts, or at most this many
/// frames (1 s at 30 fps) after it ended: a mode switch later than that answers another
/// anomaly (or none), and counting it would give that one's latency to this one.
pub const RECOGNITION_GRACE_FRAMES: u64 = 30;

/// Collects frame records and derives the switches.
#[derive(Debug, Default)]
pub struct SwitchLog {
    frames: BTreeMap<(u32, u64), FrameRecord>,
}

impl SwitchLog {
    pub fn record_truth(&mut self, episode: u32, frame: u64, capture_ns: u64, view: TruthView) {
        let r = self.frames.entry((episode, frame)).or_default();
        r.capture_ns = capture_ns;
        r.truth = Some(view);
    }
    pub fn record_decision(&mut self, episode: u32, frame: u64, mode_: u8, aem_: u8) {
        let r = self.frames.entry((episode, frame)).or_default();
        r.decision_mode = Some(mode_);
        r.decision_aem = Some(aem_);
    }
    /// The memory's lead peak of the frame's decision (`None`: an empty map).
    pub fn record_lead(&mut self, episode: u32, frame: u64, lead: Option<(f32, f32)>) {
        self.frames.entry((episode, frame)).or_default().lead = lead;
    }
    pub fn record_applied(&mut self, episode: u32, frame: u64, source: u8) {
        self.frames
            .entry((episode, frame))
            .or_default()
            .applied_source = Some(source);
    }

    /// Every anomaly: a run of frames whose truth says anomalous, with what followed it.
    pub fn switches(&self) -> Vec<Switch> {
        let mut out = Vec::new();
        let mut prev_anomalous: BTreeMap<u32, bool> = BTreeMap::new();
        let keys: Vec<(u32, u64)> = self.frames.keys().copied().collect();
        for (i, &(ep, frame)) in keys.iter().enumerate() {
            let rec = self.frames[&(ep, frame)];
            let anomalous = rec.truth.is_some_and(|t| t.anomaly != anomaly::NONE);
            let was = prev_anomalous.insert(ep, anomalous).unwrap_or(false);
            if !anomalous || was {
                continue;
            }
            let onset_ns = rec.capture_ns;
            let later = keys[i..]
                .iter()
                .take_while(|k| k.0 == ep)
                .map(|k| (k.1, self.frames[k]));
            let mut recognised = None;
            let mut first_rule = None;
            let mut recovered = None;
            let mut rec_ns = None;
            let mut recov_ns = None;
            let mut reacquired = None;
            // The first frame after the anomaly, by truth.
            let mut end_frame = None;
            for (f, r) in later.clone() {
                if end_frame.is_none() && r.truth.is_some_and(|t| t.anomaly == anomaly::NONE) {
                    end_frame = Some(f);
                }
                if end_frame.is_some() && r.truth.is_some_and(|t| t.tracking) {
                    reacquired = Some(f);
                    break;
                }
            }
            for (f, r) in later {
                if recognised.is_none()
                    && end_frame.is_some_and(|e| f > e + RECOGNITION_GRACE_FRAMES)
                {
                    break;
                }
                if recognised.is_none() && r.decision_mode == Some(mode::ANOMALY) {
                    recognised = Some(f);
                    rec_ns = Some(r.capture_ns);
                }
                if recognised.is_some()
                    && first_rule.is_none()
                    && r.applied_source.is_some_and(|s| s == 1 || s == 2)
                {
                    first_rule = Some(f);
                }
                if recognised.is_some()
                    && r.decision_aem == Some(aem::RECOVERED)
                    && r.decision_mode == Some(mode::NORMAL)
                {
                    recovered = Some(f);
                    recov_ns = Some(r.capture_ns);
                    break;
                }
            }
            let ms = |t: Option<u64>| t.map(|t| t.saturating_sub(onset_ns) as f64 / 1e6);
            out.push(Switch {
                episode: ep,
                class: rec.truth.map_or(0, |t| t.anomaly),
                onset_frame: frame,
                already_in_anomaly_mode: rec.decision_mode == Some(mode::ANOMALY),
                recognised_frame: recognised,
                first_rule_action_frame: first_rule,
                recovered_frame: recovered,
                reacquired_frame: reacquired,
                recognition_ms: ms(rec_ns),
                recovery_ms: ms(recov_ns),
            });
        }
        out
    }
}

impl SwitchLog {
    /// The causes of loss of every untracked frame, per episode; and of the frames from the
    /// onset of each anomaly after which the target was never tracked again to the end of its
    /// episode (each frame counted once, however many such anomalies it follows).
    pub fn lost_causes(&self, switches: &[Switch]) -> (BTreeMap<u32, LostCauses>, LostCauses) {
        let mut first_unrecovered: BTreeMap<u32, u64> = BTreeMap::new();
        for s in switches.iter().filter(|s| s.reacquired_frame.is_none()) {
            let e = first_unrecovered.entry(s.episode).or_insert(s.onset_frame);
            *e = (*e).min(s.onset_frame);
        }
        let mut by_episode: BTreeMap<u32, LostCauses> = BTreeMap::new();
        let mut unrecovered = LostCauses::default();
        for (&(ep, frame), r) in &self.frames {
            let entry = by_episode.entry(ep).or_default();
            if let Some(c) = r.truth.and_then(|v| lost_cause(&v, r.lead)) {
                entry.add(c);
                if first_unrecovered.get(&ep).is_some_and(|&f| frame >= f) {
                    unrecovered.add(c);
                }
            }
        }
        (by_episode, unrecovered)
    }
}

/// Medians of the switch timings, for the run summary.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct SwitchSummary {
    pub anomalies: usize,
    /// Anomalies whose onset found the decision already in anomaly mode (not in the medians).
    pub already_in_anomaly_mode: usize,
    pub recognised: usize,
    pub recovered: usize,
    /// Anomalies (all of them) after which truth saw the target tracked again.
    pub reacquired: usize,
    pub recognition_frames_p50: Option<f64>,
    pub recognition_ms_p50: Option<f64>,
    pub first_rule_action_frames_p50: Option<f64>,
    pub recovery_frames_p50: Option<f64>,
    pub recovery_ms_p50: Option<f64>,
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Some(v[(v.len() - 1) / 2])
}

pub fn summarize(all: &[Switch]) -> SwitchSummary {
    let fresh: Vec<Switch> = all
        .iter()
        .copied()
        .filter(|s| !s.already_in_anomaly_mode)
        .collect();
    let switches = &fresh[..];
    let d = |f: fn(&Switch) -> Option<u64>| {
        median(
            switches
                .iter()
                .filter_map(|s| f(s).map(|x| (x - s.onset_frame) as f64))
                .collect(),
        )
    };
    SwitchSummary {
        anomalies: all.len(),
        already_in_anomaly_mode: all.len() - switches.len(),
        recognised: switches
            .iter()
            .filter(|s| s.recognised_frame.is_some())
            .count(),
        recovered: switches
            .iter()
            .filter(|s| s.recovered_frame.is_some())
            .count(),
        reacquired: all.iter().filter(|s| s.reacquired_frame.is_some()).count(),
        recognition_frames_p50: d(|s| s.recognised_frame),
        recognition_ms_p50: median(switches.iter().filter_map(|s| s.recognition_ms).collect()),
        first_rule_action_frames_p50: d(|s| s.first_rule_action_frame),
        recovery_frames_p50: d(|s| s.recovered_frame),
        recovery_ms_p50: median(switches.iter().filter_map(|s| s.recovery_ms).collect()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Truth of one frame with only the anomaly class and tracking set.
    fn record_truth(
        log: &mut SwitchLog,
        episode: u32,
        frame: u64,
        capture_ns: u64,
        anomaly: u8,
        tracking: bool,
    ) {
        let view = TruthView {
            tracking,
            anomaly,
            in_image: true,
            ..TruthView::default()
        };
        log.record_truth(episode, frame, capture_ns, view);
    }

    #[test]
    fn an_occlusion_is_timed_from_onset_to_recovery() {
        let mut log = SwitchLog::default();
        for f in 0..40u64 {
            let truth = if (10..25).contains(&f) {
                anomaly::PROLONGED_OCCLUSION
            } else {
                anomaly::NONE
            };
            // Tracked before the occlusion and again from frame 27 on.
            record_truth(
                &mut log,
                0,
                f,
                f * 33_333_333,
                truth,
                !(10..27).contains(&f),
            );
            let (m, a) = if (14..30).contains(&f) {
                (mode::ANOMALY, aem::HANDLING)
            } else if f >= 30 {
                (mode::NORMAL, aem::RECOVERED)
            } else {
                (mode::NORMAL, aem::IDLE)
            };
            log.record_decision(0, f, m, a);
            if (14..30).contains(&f) {
                log.record_applied(0, f, 1);
            } else {
                log.record_applied(0, f, 0);
            }
        }
        let s = log.switches();
        assert_eq!(s.len(), 1);
        let sw = s[0];
        assert_eq!(
            (
                sw.onset_frame,
                sw.recognised_frame,
                sw.first_rule_action_frame,
                sw.recovered_frame
            ),
            (10, Some(14), Some(14), Some(30))
        );
        assert_eq!(sw.reacquired_frame, Some(27));
        assert!((sw.recognition_ms.unwrap() - 133.33).abs() < 0.1);
        assert!(!sw.already_in_anomaly_mode);
        let sum = summarize(&s);
        assert_eq!(sum.recognition_frames_p50, Some(4.0));
        assert_eq!(sum.recovery_frames_p50, Some(20.0));
    }

    #[test]
    fn an_onset_during_anomaly_handling_is_kept_out_of_the_latency_medians() {
        let mut log = SwitchLog::default();
        for f in 0..10u64 {
            record_truth(
                &mut log,
                1,
                f,
                f,
                if f >= 5 {
                    anomaly::PROLONGED_OCCLUSION
                } else {
                    anomaly::NONE
                },
                f < 5,
            );
            log.record_decision(1, f, mode::ANOMALY, aem::HANDLING);
        }
        let s = log.switches();
        assert!(s[0].already_in_anomaly_mode);
        let sum = summarize(&s);
        assert_eq!(
            (
                sum.anomalies,
                sum.already_in_anomaly_mode,
                sum.recognition_frames_p50
            ),
            (1, 1, None)
        );
    }

    #[test]
    fn an_unrecognised_anomaly_is_reported_as_such() {
        let mut log = SwitchLog::default();
        for f in 0..10u64 {
            record_truth(
                &mut log,
                2,
                f,
                f,
                if f >= 3 {
                    anomaly::INTENSE_INTERFERENCE
                } else {
                    anomaly::NONE
                },
                true,
            );
            log.record_decision(2, f, mode::NORMAL, aem::IDLE);
        }
        let s = log.switches();
        assert_eq!(s.len(), 1);
        assert_eq!(s[0].recognised_frame, None);
        assert_eq!(summarize(&s).recognised, 0);
        // Tracked by truth all along, but the interference never ended: not reacquired.
        assert_eq!(s[0].reacquired_frame, None);
    }

    /// Interference by truth on frames 10..20 of 200, the decision in anomaly mode from frame
    /// `switch_at` on.
    fn interference_then_switch_at(switch_at: u64) -> Vec<Switch> {
        let mut log = SwitchLog::default();
        for f in 0..200u64 {
            let truth = if (10..20).contains(&f) {
                anomaly::INTENSE_INTERFERENCE
            } else {
                anomaly::NONE
            };
            record_truth(&mut log, 4, f, f, truth, true);
            let m = if f >= switch_at {
                mode::ANOMALY
            } else {
                mode::NORMAL
            };
            log.record_decision(4, f, m, aem::IDLE);
        }
        log.switches()
    }

    #[test]
    fn a_mode_switch_long_after_the_anomaly_ended_is_not_its_recognition() {
        // The ACM switches at frame 150, for something else.
        let s = interference_then_switch_at(150);
        assert_eq!((s.len(), s[0].recognised_frame), (1, None));
        // Within the grace after the end (frame 20) it still counts.
        let late = 20 + RECOGNITION_GRACE_FRAMES;
        assert_eq!(
            interference_then_switch_at(late)[0].recognised_frame,
            Some(late)
        );
    }

    #[test]
    fn a_target_lost_for_good_is_not_reacquired() {
        let mut log = SwitchLog::default();
        for f in 0..30u64 {
            let occluded = (5..12).contains(&f);
            let truth = if occluded {
                anomaly::PROLONGED_OCCLUSION
            } else {
                anomaly::NONE
            };
            // The occluder is passed at frame 12 but the agent never finds the target again.
            record_truth(&mut log, 3, f, f, truth, f < 5);
            log.record_decision(3, f, mode::NORMAL, aem::IDLE);
        }
        let s = log.switches();
        assert_eq!((s.len(), s[0].reacquired_frame), (1, None));
        assert_eq!(summarize(&s).reacquired, 0);
    }
}
