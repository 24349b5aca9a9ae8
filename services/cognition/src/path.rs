//! Planar geometry for the rules: the boundary circle of an obstacle (paper, Methods, Rule 1:
//! "the boundary of the obstacle ... where r denotes the radius"), the shortest way around it
//! (tangent, arc, tangent), and segment tests.

use std::f32::consts::{PI, TAU};

/// A point on the ground plane, world metres.
pub type P2 = (f32, f32);

/// Most points one arc path carries (a half circle at the smallest arc step of 1 degree
/// would need more; the plan rejects arcs it cannot hold by widening the step).
pub const MAX_ARC_POINTS: usize = 40;

/// Angle wrapped into (-pi, pi].
pub fn wrap_angle(a: f32) -> f32 {
    let w = (a + PI).rem_euclid(TAU) - PI;
    if w <= -PI {
        w + TAU
    } else {
        w
    }
}

/// Angle wrapped into [0, 2 pi).
fn wrap_positive(a: f32) -> f32 {
    a.rem_euclid(TAU)
}

pub fn dist(a: P2, b: P2) -> f32 {
    (a.0 - b.0).hypot(a.1 - b.1)
}

/// Unit vector of `v`, or `None` when it is (nearly) zero.
pub fn unit(v: P2) -> Option<P2> {
    let n = v.0.hypot(v.1);
    (n > 1e-4 && n.is_finite()).then(|| (v.0 / n, v.1 / n))
}

/// Distance from `p` to the segment `a`-`b`.
pub fn point_segment_distance(p: P2, a: P2, b: P2) -> f32 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = dx * dx + dy * dy;
    if len2 <= 1e-12 {
        return dist(p, a);
    }
    let t = (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / len2).clamp(0.0, 1.0);
    dist(p, (a.0 + t * dx, a.1 + t * dy))
}

/// Whether the segment `a`-`b` passes strictly inside the circle (`c`, `r`).
pub fn segment_hits_circle(a: P2, b: P2, c: P2, r: f32) -> bool {
    point_segment_distance(c, a, b) < r
}

/// A path around a circle: the points to fly through after the start, ending at the goal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArcPath {
    /// Length of tangent + arc + tangent, metres.
    pub length: f32,
    /// Counter-clockwise around the centre.
    pub ccw: bool,
    pub points: [P2; MAX_ARC_POINTS],
    pub n: usize,
}

impl ArcPath {
    pub fn points(&self) -> &[P2] {
        &self.points[..self.n]
    }
}

/// The shorter of the two tangent-arc-tangent paths from `u` to `g` around the circle
/// (`o`, `r_path`), sampled every `step` radians of arc (points lie on the circle of radius
/// `r_path`, so chords between them stay outside `r_path * cos(step / 2)`). Both ends must lie
/// outside the circle; returns `None` otherwise.
pub fn around_circle(u: P2, g: P2, o: P2, r_path: f32, step: f32) -> Option<ArcPath> {
    let du = dist(u, o);
    let dg = dist(g, o);
    if !(du >= r_path && dg >= r_path && r_path > 0.0 && step > 0.0) {
        return None;
    }
    let phi_u = (u.1 - o.1).atan2(u.0 - o.0);
    let phi_g = (g.1 - o.1).atan2(g.0 - o.0);
    let alpha_u = (r_path / du).clamp(-1.0, 1.0).acos();
    let alpha_g = (r_path / dg).clamp(-1.0, 1.0).acos();
    let tangents =
        (du * du - r_path * r_path).max(0.0).sqrt() + (dg * dg - r_path * r_path).max(0.0).sqrt();
    // Counter-clockwise: leave u on the tangent ahead of it, join g's tangent behind it.
    let ccw_start = phi_u + alpha_u;
    let ccw_arc = wrap_positive(phi_g - alpha_g - ccw_start);
    let cw_start = phi_u - alpha_u;
    let cw_arc = wrap_positive(cw_start - (phi_g + alpha_g));
    let (ccw, start, arc) = if ccw_arc <= cw_arc {
        (true, ccw_start, ccw_arc)
    } else {
        (false, cw_start, cw_arc)
    };
    let mut path = ArcPath {
        length: tangents + r_path * arc,
        ccw,
        points: [(0.0, 0.0); MAX_ARC_POINTS],
        n: 0,
    };
    let segments = ((arc / step).ceil() as usize).clamp(1, MAX_ARC_POINTS - 2);
    let sign = if ccw { 1.0 } else { -1.0 };
    for i in 0..=segments {
        let th = start + sign * arc * i as f32 / segments as f32;
        path.points[path.n] = (o.0 + r_path * th.cos(), o.1 + r_path * th.sin());
        path.n += 1;
    }
    path.points[path.n] = g;
    path.n += 1;
    Some(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_path_around_a_circle_stays_outside_it_and_takes_the_shorter_side() {
        let o = (20.0, 0.0);
        let r = 7.0;
        let step = 20f32.to_radians();
        let r_path = r / (step / 2.0).cos();
        // Goal slightly to the +y side of the far point: passing by +y (clockwise when coming
        // from -x) is shorter.
        let p = around_circle((0.0, 0.0), (32.0, 3.0), o, r_path, step).expect("path");
        assert!(!p.ccw);
        assert!(p.points().iter().all(|q| q.1 >= -1e-3), "{:?}", p.points());
        let mut prev = (0.0, 0.0);
        for &q in p.points() {
            assert!(
                point_segment_distance(o, prev, q) >= r - 1e-3,
                "{prev:?} -> {q:?}"
            );
            prev = q;
        }
        assert_eq!(p.points()[p.n - 1], (32.0, 3.0));
        let mirrored = around_circle((0.0, 0.0), (32.0, -3.0), o, r_path, step).expect("path");
        assert!(mirrored.ccw);
        assert!((mirrored.length - p.length).abs() < 1e-3);
        // Longer than the straight line, shorter than half the circumference plus the ends.
        assert!(p.length > 32.0 && p.length < 20.0 + 12.0 + PI * r_path);
    }

    #[test]
    fn angles_wrap_into_the_half_open_interval() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-5);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-5);
        assert!((wrap_angle(0.5) - 0.5).abs() < 1e-6);
        assert!((wrap_angle(-0.5 - TAU) + 0.5).abs() < 1e-5);
    }
}
