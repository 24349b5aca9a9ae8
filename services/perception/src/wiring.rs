//! Small pure helpers the stage binary uses around the engine (no transport code here, so
//! they are tested like the rest of the library).

use shared_types::Templates;

/// Tells a new template set from the one already taken up (paper: the templates are the
/// provided target images; the simulator may replace them, e.g. per episode), by
/// [`Templates::generation`].
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct TemplateTracker {
    taken: Option<u32>,
}

impl TemplateTracker {
    /// True when `templates` differs from the set last taken up (always for the first one);
    /// remembers it as taken.
    pub fn take(&mut self, templates: &Templates) -> bool {
        let new = self.taken != Some(templates.generation);
        self.taken = Some(templates.generation);
        new
    }

    /// Generation of the set last taken up.
    pub fn generation(&self) -> Option<u32> {
        self.taken
    }
}

/// Rate limit for a log line that bad input could repeat every frame: the first occurrence
/// is logged, then one in `every`, each with the running count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Throttle {
    every: u64,
    count: u64,
}

impl Throttle {
    pub fn new(every: u64) -> Self {
        Throttle {
            every: every.max(1),
            count: 0,
        }
    }

    /// Counts one occurrence; true when this one should be logged.
    pub fn hit(&mut self) -> bool {
        self.count += 1;
        (self.count - 1).is_multiple_of(self.every)
    }

    /// Occurrences so far.
    pub fn count(&self) -> u64 {
        self.count
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_template_set_is_new_only_when_its_generation_changes() {
        let mut t = <Templates as shared_types::Message>::boxed_zeroed();
        let mut tracker = TemplateTracker::default();
        assert!(tracker.take(&t), "the first set is new, even generation 0");
        assert!(!tracker.take(&t), "the same set again is not");
        t.generation = 1;
        assert!(tracker.take(&t));
        assert!(!tracker.take(&t));
        assert_eq!(tracker.generation(), Some(1));
    }

    #[test]
    fn the_throttle_logs_the_first_and_then_one_in_n() {
        let mut t = Throttle::new(3);
        let logged: Vec<bool> = (0..7).map(|_| t.hit()).collect();
        assert_eq!(logged, [true, false, false, true, false, false, true]);
        assert_eq!(t.count(), 7);
    }
}
