//! Greedy acting without two-step loops (an addition to the paper, which acts greedily on the
//! Q-values in evaluation). A greedy network can fall into a loop of two actions that undo
//! each other (turn left, turn right, turn left, ...): the second state looks like the first,
//! so it chooses as it did, and the UAV stands still for good. Measured on the shipped
//! CEL(Rules) over the tuning set: 4 of 45 failures hold such a loop of 100 frames or more, no
//! success does (docs/policy.md, "Breaking two-step loops").
//!
//! After `after` policy steps in a row each of which undid the one before, the action that
//! would undo the last one again is refused and the best of the other eleven is taken.

use crate::dqn::argmax;
use shared_types::FlightAction;

/// The last policy action of an episode and how many steps in a row have undone the one
/// before.
#[derive(Debug, Clone, Default)]
pub struct LoopBreaker {
    after: u32,
    last: Option<u8>,
    undoing: u32,
}

impl LoopBreaker {
    /// Refuses an undoing action after `after` undoing steps in a row; 0: never (greedy).
    pub fn new(after: u32) -> Self {
        LoopBreaker {
            after,
            last: None,
            undoing: 0,
        }
    }

    /// A new episode, or a step the policy did not choose (a rule's, a hold): the chain of
    /// the policy's own steps starts again.
    pub fn interrupt(&mut self) {
        self.last = None;
        self.undoing = 0;
    }

    /// The action for Q-values `q` (one per action), and its value; remembered as the last.
    pub fn choose(&mut self, q: &[f32]) -> (u8, f32) {
        let (best, value) = argmax(q);
        let undoes = |a: usize, last: Option<u8>| {
            last.and_then(FlightAction::from_index)
                .is_some_and(|l| l.inverse().index() as usize == a)
        };
        let (chosen, value) =
            if self.after > 0 && self.undoing >= self.after && undoes(best, self.last) {
                q.iter().enumerate().filter(|&(a, _)| a != best).fold(
                    (best, f32::NEG_INFINITY),
                    |(ba, bv), (a, &v)| {
                        if v > bv {
                            (a, v)
                        } else {
                            (ba, bv)
                        }
                    },
                )
            } else {
                (best, value)
            };
        self.undoing = if undoes(chosen, self.last) {
            self.undoing + 1
        } else {
            0
        };
        self.last = Some(chosen as u8);
        (chosen as u8, value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Q-values whose best action is `best`, `second` next.
    fn q(best: FlightAction, second: FlightAction) -> [f32; 12] {
        let mut q = [0.0; 12];
        q[best.index() as usize] = 2.0;
        q[second.index() as usize] = 1.0;
        q
    }

    #[test]
    fn after_the_set_number_of_undoing_steps_the_undoing_action_is_refused() {
        let mut lb = LoopBreaker::new(3);
        let left = q(FlightAction::RotateLeft, FlightAction::Forward);
        let right = q(FlightAction::RotateRight, FlightAction::Forward);
        let taken: Vec<u8> = (0..6)
            .map(|i| lb.choose(if i % 2 == 0 { &left } else { &right }).0)
            .collect();
        let (l, r, f) = (
            FlightAction::RotateLeft.index(),
            FlightAction::RotateRight.index(),
            FlightAction::Forward.index(),
        );
        // Three undoing steps are let through; the fourth undoing choice becomes the next best.
        assert_eq!(taken, vec![l, r, l, r, f, r]);
    }

    #[test]
    fn off_or_interrupted_it_acts_greedily() {
        let left = q(FlightAction::RotateLeft, FlightAction::Forward);
        let right = q(FlightAction::RotateRight, FlightAction::Forward);
        let mut off = LoopBreaker::new(0);
        let mut interrupted = LoopBreaker::new(1);
        for i in 0..8 {
            let qs = if i % 2 == 0 { &left } else { &right };
            let greedy = argmax(qs).0 as u8;
            assert_eq!(off.choose(qs).0, greedy);
            interrupted.interrupt();
            assert_eq!(interrupted.choose(qs).0, greedy);
        }
    }
}
