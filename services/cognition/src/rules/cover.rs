//! Rule 1's cover path (route "watch", `rule_one.watch_follow_cover`): where a target hidden
//! under a long cover walks. A roofed passage or a row of trees over a path is a chain of
//! obstacles whose boundary circles touch; a target that went under one end walks along the
//! chain and comes out at the other (paper, Methods, Rule 1: contact is re-established "on
//! the opposite side of the obstruction"). The chain is followed from the occluder at the last
//! sighting in the direction the target was heading, each link to the touching obstacle that
//! carries furthest on without turning back more than `watch_cover_turn_deg`
//! (docs/cognition.md, "Rule 1: following the cover").

use super::*;

/// Most points a cover path holds (the last sighting, the chain's centres, the exit).
pub const MAX_COVER_POINTS: usize = 32;

/// A polyline from the last sighting along the chain of touching obstacles to its far end.
#[derive(Debug, Clone, Copy)]
pub struct CoverPath {
    points: [P2; MAX_COVER_POINTS],
    n: usize,
}

/// How a cover path is looked for.
#[derive(Debug, Clone, Copy)]
pub struct CoverSearch {
    /// The chain starts at the obstacle whose boundary is nearest the last sighting, if it is
    /// within this distance of it, metres.
    pub reach_m: f32,
    /// Two obstacles are linked when their boundary circles are at most this far apart.
    pub gap_m: f32,
    /// A link turns at most this far from the direction of the previous one, radians.
    pub max_turn: f32,
    /// The path goes on this far past the exit along the last link, metres: the target
    /// walks on once it is out.
    pub beyond_m: f32,
}

impl CoverPath {
    /// The cover path of Rule 1's watch settings (`watch_follow_cover` and the
    /// `watch_cover_*` keys) from the sighting at `from` with `velocity`; `None` with the
    /// setting off, no world map or no velocity.
    pub fn for_watch(
        r1: &crate::config::RuleOneConfig,
        world: Option<&WorldView>,
        from: P2,
        velocity: Option<P2>,
    ) -> Option<CoverPath> {
        if !r1.watch_follow_cover {
            return None;
        }
        let search = CoverSearch {
            reach_m: r1.watch_cover_reach_m,
            gap_m: r1.watch_cover_gap_m,
            max_turn: r1.watch_cover_turn_deg.to_radians(),
            beyond_m: r1.watch_cover_beyond_m,
        };
        CoverPath::find(world?, from, velocity?, &search)
    }

    /// The cover path of a target last seen at `from` heading along `heading` (any length),
    /// or `None` when no obstacle covers the sighting or the chain does not lead on.
    pub fn find(world: &WorldView, from: P2, heading: P2, s: &CoverSearch) -> Option<CoverPath> {
        let mut dir = unit(heading)?;
        let obstacles = world.obstacles();
        let (start, _) = obstacles
            .iter()
            .enumerate()
            .map(|(i, o)| (i, (dist(from, (o.cx, o.cy)) - o.radius).max(0.0)))
            .filter(|(_, d)| *d <= s.reach_m)
            .min_by(|a, b| a.1.total_cmp(&b.1))?;
        let mut path = CoverPath {
            points: [(0.0, 0.0); MAX_COVER_POINTS],
            n: 0,
        };
        path.push(from);
        let mut used = [false; shared_types::constants::MAX_OBSTACLES];
        let mut at = start;
        used[at] = true;
        let first = (obstacles[at].cx, obstacles[at].cy);
        let min_cos = s.max_turn.cos();
        // The first centre only when it lies ahead along the heading (the target may be past
        // it, or beside it); the heading, not the step to it, sets the first direction.
        if let Some(d) = unit((first.0 - from.0, first.1 - from.1)) {
            if d.0 * dir.0 + d.1 * dir.1 >= min_cos {
                path.push(first);
            }
        }
        while path.n < MAX_COVER_POINTS - 1 {
            let here = obstacles[at];
            let next = obstacles
                .iter()
                .enumerate()
                .filter(|(j, _)| !used[*j])
                .filter_map(|(j, o)| {
                    let (dx, dy) = (o.cx - here.cx, o.cy - here.cy);
                    let d = dx.hypot(dy);
                    if d < 1e-3 || d - here.radius - o.radius > s.gap_m {
                        return None;
                    }
                    let cos = (dx * dir.0 + dy * dir.1) / d;
                    (cos >= min_cos).then_some((j, d * cos))
                })
                .max_by(|a, b| a.1.total_cmp(&b.1));
            let Some((j, _)) = next else { break };
            let o = obstacles[j];
            if let Some(d) = unit((o.cx - here.cx, o.cy - here.cy)) {
                dir = d;
            }
            used[j] = true;
            at = j;
            path.push((o.cx, o.cy));
        }
        // The exit: the last obstacle's far edge along the last link.
        let last = obstacles[at];
        path.push((last.cx + dir.0 * last.radius, last.cy + dir.1 * last.radius));
        if s.beyond_m > 0.0 {
            let r = last.radius + s.beyond_m;
            path.push((last.cx + dir.0 * r, last.cy + dir.1 * r));
        }
        (path.length() > 1e-3).then_some(path)
    }

    fn push(&mut self, p: P2) {
        if self.n < MAX_COVER_POINTS {
            self.points[self.n] = p;
            self.n += 1;
        }
    }

    /// The points, from the last sighting to the exit.
    pub fn points(&self) -> &[P2] {
        &self.points[..self.n]
    }

    /// Length of the polyline, metres.
    pub fn length(&self) -> f32 {
        self.points().windows(2).map(|w| dist(w[0], w[1])).sum()
    }

    /// The point `s` metres along the path (held at the exit past its end).
    pub fn at(&self, s: f32) -> P2 {
        let mut left = s.max(0.0);
        for w in self.points().windows(2) {
            let d = dist(w[0], w[1]);
            if left <= d && d > 0.0 {
                let k = left / d;
                return (
                    w[0].0 + (w[1].0 - w[0].0) * k,
                    w[0].1 + (w[1].1 - w[0].1) * k,
                );
            }
            left -= d;
        }
        self.points[self.n.saturating_sub(1)]
    }
}

/// A world of buildings given as (x, y, radius), for tests.
#[cfg(test)]
pub(crate) fn test_view(obstacles: &[(f32, f32, f32)]) -> WorldView {
    let obstacles: Vec<Obstacle> = obstacles
        .iter()
        .map(|&(x, y, r)| crate::tests::building(x, y, r, 5.0))
        .collect();
    WorldView::from_map(&crate::tests::world(&obstacles))
        .expect("valid")
        .0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn search() -> CoverSearch {
        CoverSearch {
            reach_m: 3.0,
            gap_m: 1.0,
            max_turn: 60f32.to_radians(),
            beyond_m: 0.0,
        }
    }

    #[test]
    fn a_target_under_a_roof_that_turns_the_corner_is_predicted_along_the_roof_to_its_far_end() {
        // A passage of touching boxes east along y = 0, round a corner, then north at x = 33;
        // a lone building beside it that the chain must not take.
        let w = test_view(&[
            (4.0, 0.0, 5.0),
            (12.0, 0.0, 5.0),
            (20.0, 0.0, 5.0),
            (28.0, 0.0, 5.0),
            (33.0, 5.0, 5.0),
            (33.0, 13.0, 5.0),
            (33.0, 21.0, 5.0),
            (12.0, -30.0, 5.0),
        ]);
        let p = CoverPath::find(&w, (0.0, 0.0), (1.2, 0.0), &search()).expect("a path");
        let last = *p.points().last().expect("points");
        assert!(
            (last.0 - 33.0).abs() < 1e-3 && (last.1 - 26.0).abs() < 1e-3,
            "{p:?}"
        );
        assert!(
            p.points().iter().all(|q| q.1 > -10.0),
            "the lone building is not on it"
        );
        let mid = p.at(20.0);
        assert!((mid.0 - 20.0).abs() < 1e-3 && mid.1.abs() < 1e-3, "{mid:?}");
        assert_eq!(p.at(1e6), last, "held at the exit");
        let on = CoverSearch {
            beyond_m: 3.0,
            ..search()
        };
        let p = CoverPath::find(&w, (0.0, 0.0), (1.2, 0.0), &on).expect("a path");
        let end = *p.points().last().expect("points");
        assert!(
            (end.0 - 33.0).abs() < 1e-3 && (end.1 - 29.0).abs() < 1e-3,
            "{end:?}"
        );
    }

    #[test]
    fn no_cover_path_without_an_obstacle_at_the_sighting_or_a_heading() {
        let w = test_view(&[(20.0, 0.0, 2.0)]);
        assert!(CoverPath::find(&w, (0.0, 0.0), (1.0, 0.0), &search()).is_none());
        let w = test_view(&[(1.0, 0.0, 2.0)]);
        assert!(CoverPath::find(&w, (0.0, 0.0), (0.0, 0.0), &search()).is_none());
    }
}
