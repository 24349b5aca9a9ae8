//! Fixed-size records the rules plan from: where the target was seen (its heading for Rule 1)
//! and where the UAV flew (the way back for Rule 2), each in a `shared_types::ring::Ring`: no
//! allocation after construction.

use shared_types::ring::Ring;
use shared_types::UavPose;

/// Capacity of the target sightings ring.
pub const SIGHTINGS: usize = 128;
/// Capacity of the breadcrumb ring (at 1 m spacing: the last 256 m of flight).
pub const BREADCRUMBS: usize = 256;

/// One target sighting: the landmark the memory recorded on a frame.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Sighting {
    pub frame: u64,
    pub x: f32,
    pub y: f32,
}

/// The target's recent positions, for its heading (paper, Methods, Rule 2: "the historical
/// sequential observation data {T(x_t^(i), y_t^(i))}").
#[derive(Debug, Clone)]
pub struct TargetTrack {
    ring: Ring<Sighting>,
}

impl Default for TargetTrack {
    fn default() -> Self {
        TargetTrack {
            ring: Ring::with_capacity(SIGHTINGS),
        }
    }
}

impl TargetTrack {
    pub fn reset(&mut self) {
        self.ring.clear();
    }

    /// Records a sighting unless it repeats the newest one's frame.
    pub fn observe(&mut self, s: Sighting) {
        if self.newest().is_some_and(|n| n.frame == s.frame) {
            return;
        }
        self.ring.push(s);
    }

    pub fn newest(&self) -> Option<Sighting> {
        self.ring.newest().copied()
    }

    /// Velocity over the sightings within `window` frames of the newest, m/s; `None` with
    /// fewer than two sightings or below `min_speed`.
    pub fn velocity(&self, window: u64, fps: f32, min_speed: f32) -> Option<(f32, f32)> {
        let newest = self.newest()?;
        let mut oldest = newest;
        for &s in self.ring.iter().rev().skip(1) {
            if newest.frame.saturating_sub(s.frame) > window {
                break;
            }
            oldest = s;
        }
        let dt = newest.frame.saturating_sub(oldest.frame) as f32 / fps;
        if dt <= 0.0 {
            return None;
        }
        let v = ((newest.x - oldest.x) / dt, (newest.y - oldest.y) / dt);
        (v.0.hypot(v.1) >= min_speed.max(1e-6)).then_some(v)
    }
}

/// One point of the UAV's own path.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Crumb {
    pub frame: u64,
    pub x: f32,
    pub y: f32,
    pub z: f32,
}

/// The UAV's recorded path, newest last.
#[derive(Debug, Clone)]
pub struct Breadcrumbs {
    ring: Ring<Crumb>,
}

impl Default for Breadcrumbs {
    fn default() -> Self {
        Breadcrumbs {
            ring: Ring::with_capacity(BREADCRUMBS),
        }
    }
}

impl Breadcrumbs {
    pub fn reset(&mut self) {
        self.ring.clear();
    }

    fn newest(&self) -> Option<Crumb> {
        self.ring.newest().copied()
    }

    /// Records the pose when it is `spacing` metres from the newest crumb (or the first).
    pub fn record(&mut self, frame: u64, pose: &UavPose, spacing: f32) {
        if let Some(n) = self.newest() {
            let d =
                ((pose.x - n.x).powi(2) + (pose.y - n.y).powi(2) + (pose.z - n.z).powi(2)).sqrt();
            if d < spacing {
                return;
            }
        }
        self.ring.push(Crumb {
            frame,
            x: pose.x,
            y: pose.y,
            z: pose.z,
        });
    }

    /// Crumbs recorded at or after `since`, newest first (the way back).
    pub fn back_to(&self, since: u64) -> impl Iterator<Item = Crumb> + '_ {
        self.ring
            .iter()
            .rev()
            .copied()
            .take_while(move |c| c.frame >= since)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_heading_is_the_displacement_over_the_window() {
        let mut t = TargetTrack::default();
        for k in 0..40u64 {
            t.observe(Sighting {
                frame: k,
                x: 0.05 * k as f32,
                y: 0.0,
            });
        }
        // 0.05 m per frame at 30 fps = 1.5 m/s along +x.
        let v = t.velocity(30, 30.0, 0.2).expect("moving");
        assert!((v.0 - 1.5).abs() < 1e-3 && v.1.abs() < 1e-6, "{v:?}");
        assert_eq!(t.velocity(30, 30.0, 2.0), None);
    }

    #[test]
    fn breadcrumbs_are_spaced_and_read_back_newest_first() {
        let mut b = Breadcrumbs::default();
        for k in 0..20u64 {
            let p = UavPose {
                x: 0.3 * k as f32,
                ..UavPose::default()
            };
            b.record(k, &p, 1.0);
        }
        let back: Vec<_> = b.back_to(8).collect();
        assert!(back.windows(2).all(|w| w[0].frame > w[1].frame));
        assert!(back.iter().all(|c| c.frame >= 8));
        assert_eq!(back.first().map(|c| c.frame), Some(16));
    }
}
