//! The episode protocol of the simulator stage, free of transport: which action applies to
//! which frame, and what counts as a deadline miss or a rejected action (DESIGN.md, Time).

use shared_types::{Action, FlightAction, Header};

/// Why an action was not applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// The index is outside 0..11 (and not the explicit hold value).
    BadIndex(u8),
    /// The action answers another run, episode or an older frame.
    NotForLatestFrame { frame_id: u64 },
    /// The current frame already has an action.
    Duplicate,
}

/// What to do with an action that arrived for the current frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Apply(FlightAction),
    /// An explicit hold (NO_ACTION): valid, the UAV hovers.
    Hold,
    Reject(Rejection),
}

/// Checks an action against the frame that is waiting for one.
pub fn judge_action(action: &Action, current: &Header, already_answered: bool) -> Verdict {
    let h = &action.header;
    if h.run_id != current.run_id || h.episode != current.episode || h.frame_id != current.frame_id
    {
        return Verdict::Reject(Rejection::NotForLatestFrame {
            frame_id: h.frame_id,
        });
    }
    if already_answered {
        return Verdict::Reject(Rejection::Duplicate);
    }
    if action.action == shared_types::NO_ACTION {
        return Verdict::Hold;
    }
    match FlightAction::from_index(action.action) {
        Some(a) => Verdict::Apply(a),
        None => Verdict::Reject(Rejection::BadIndex(action.action)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::Message;

    fn action(frame: u64, index: u8) -> Action {
        let mut a = Action::zeroed();
        a.header.run_id = 9;
        a.header.episode = 2;
        a.header.frame_id = frame;
        a.action = index;
        a
    }

    fn current(frame: u64) -> Header {
        Header {
            run_id: 9,
            episode: 2,
            frame_id: frame,
            ..Header::default()
        }
    }

    #[test]
    fn an_action_for_the_latest_frame_is_applied() {
        assert_eq!(
            judge_action(&action(5, 4), &current(5), false),
            Verdict::Apply(FlightAction::Forward)
        );
        assert_eq!(
            judge_action(&action(5, shared_types::NO_ACTION), &current(5), false),
            Verdict::Hold
        );
    }

    #[test]
    fn an_index_outside_the_twelve_actions_is_rejected() {
        assert_eq!(
            judge_action(&action(5, 12), &current(5), false),
            Verdict::Reject(Rejection::BadIndex(12))
        );
    }

    #[test]
    fn a_stale_or_foreign_action_is_never_applied() {
        assert_eq!(
            judge_action(&action(4, 1), &current(5), false),
            Verdict::Reject(Rejection::NotForLatestFrame { frame_id: 4 })
        );
        let mut other_episode = action(5, 1);
        other_episode.header.episode = 1;
        assert!(matches!(
            judge_action(&other_episode, &current(5), false),
            Verdict::Reject(_)
        ));
        assert_eq!(
            judge_action(&action(5, 1), &current(5), true),
            Verdict::Reject(Rejection::Duplicate)
        );
    }
}
