//! How a stage waits for its inputs (docs/benchmarks.md, "Wait strategies").
//!
//! `block` sleeps on the inputs' events, as iceoryx2's WaitSet does: nothing is spent between
//! frames, but every hop pays the wake-up of a sleeping process (30-150 us on this project's
//! VM at 30 fps, against 4-6 us back to back). `spin:US` learns when each input's samples
//! arrive and, from US microseconds before the next expected arrival until US after it, polls
//! the subscriber in shared memory instead of sleeping, so a sample that comes in that window
//! is taken without a wake-up; outside the window, and when the sample is late, it blocks as
//! before. It pays at most 2 x US of polling per input sample, and only where arrivals are
//! periodic (realtime runs); in lockstep the window is usually missed and it costs a little
//! CPU for nothing.

use std::fmt;
use std::str::FromStr;

/// The largest spin window, microseconds (a frame at 30 fps is 33,333 us).
pub const MAX_SPIN_US: u32 = 100_000;

/// How [`crate::Stage::run`] waits between inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WaitStrategy {
    /// Sleep on the inputs' events.
    #[default]
    Block,
    /// Poll the subscribers from `window_us` before an input's expected arrival until
    /// `window_us` after it; block otherwise.
    Spin { window_us: u32 },
}

/// A wait strategy that could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("wait strategy '{text}': {reason} (expected `block` or `spin:US`, US in 1..={MAX_SPIN_US} microseconds)")]
pub struct WaitStrategyError {
    pub text: String,
    pub reason: &'static str,
}

impl FromStr for WaitStrategy {
    type Err = WaitStrategyError;
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let err = |reason| WaitStrategyError {
            text: text.to_string(),
            reason,
        };
        match text.trim() {
            "block" => Ok(WaitStrategy::Block),
            t => {
                let us = t
                    .strip_prefix("spin:")
                    .ok_or_else(|| err("unknown strategy"))?;
                let window_us: u32 = us
                    .trim()
                    .parse()
                    .map_err(|_| err("the window is not a whole number"))?;
                if window_us == 0 || window_us > MAX_SPIN_US {
                    return Err(err("the window is out of range"));
                }
                Ok(WaitStrategy::Spin { window_us })
            }
        }
    }
}

impl fmt::Display for WaitStrategy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            WaitStrategy::Block => write!(f, "block"),
            WaitStrategy::Spin { window_us } => write!(f, "spin:{window_us}"),
        }
    }
}

/// Gaps longer than this (an episode's end, a pause) are not a period.
const MAX_PERIOD_NS: u64 = 1_000_000_000;

/// When an input's next sample is expected.
///
/// With the samples' capture stamps ([`ArrivalClock::captured`]): the next capture (the last
/// one plus the capture period, smoothed) plus the mean delay from capture to arrival at this
/// stage (an exponential mean with weight 1/8). The simulator's clock is periodic, so the
/// prediction errs only by this frame's delay against the mean, where the last arrival plus
/// the interval (below) errs by the difference of two frames' delays: half the variance.
/// Without capture stamps: its last arrival plus the interval between arrivals, smoothed (an
/// exponential mean with weight 1/8 for the newest interval).
#[derive(Debug, Clone, Copy, Default)]
pub struct ArrivalClock {
    last_ns: Option<u64>,
    period_ns: Option<u64>,
    /// The arrival the window was already spent on (it is spent once per sample).
    spent_after: Option<u64>,
    /// Capture stamp of the last sample, and the smoothed interval between captures.
    capture_ns: Option<u64>,
    capture_period_ns: Option<u64>,
    /// Smoothed delay from capture to arrival here.
    delay_ns: Option<u64>,
    /// The arrival `capture_ns` belongs to.
    captured_at: Option<u64>,
}

/// An exponential mean with weight 1/8 for the newest value.
fn smooth(mean: Option<u64>, value: u64) -> u64 {
    mean.map_or(value, |m| (m * 7 + value) / 8)
}

impl ArrivalClock {
    /// The sample that arrived last was captured at `capture_ns` (its header's), if known.
    pub fn captured(&mut self, capture_ns: Option<u64>) {
        let (Some(c), Some(arrival)) = (capture_ns, self.last_ns) else {
            return;
        };
        // A stamp no newer than the last one is a sample the stage has not taken yet (the
        // input still holds its predecessor's): it says nothing about this arrival.
        if arrival < c || arrival - c >= MAX_PERIOD_NS || self.capture_ns.is_some_and(|l| c <= l) {
            return;
        }
        if let Some(last) = self.capture_ns {
            let dt = c - last;
            if dt < MAX_PERIOD_NS {
                self.capture_period_ns = Some(smooth(self.capture_period_ns, dt));
            }
        }
        self.capture_ns = Some(c);
        self.captured_at = Some(arrival);
        self.delay_ns = Some(smooth(self.delay_ns, arrival - c));
    }

    /// A sample arrived at `now_ns`.
    pub fn arrived(&mut self, now_ns: u64) {
        if let Some(last) = self.last_ns {
            let dt = now_ns.saturating_sub(last);
            if dt > 0 && dt < MAX_PERIOD_NS {
                self.period_ns = Some(smooth(self.period_ns, dt));
            }
        }
        self.last_ns = Some(now_ns);
    }

    /// The window `[start, end]` around the next expected arrival, unless no period is known
    /// yet or the window for this sample was already spent.
    pub fn window(&self, half_ns: u64) -> Option<(u64, u64)> {
        let last = self.last_ns?;
        if self.spent_after == Some(last) {
            return None;
        }
        let expected = match (self.capture_ns, self.capture_period_ns, self.delay_ns) {
            // Only with the last arrival's own capture stamp (one that came without a stamp
            // falls back to the arrivals).
            (Some(c), Some(p), Some(d)) if self.captured_at == Some(last) => c + p + d,
            _ => last + self.period_ns?,
        };
        Some((expected.saturating_sub(half_ns), expected + half_ns))
    }

    /// The window for the next sample was spent (polled through, or passed): block until
    /// the sample comes.
    pub fn spend(&mut self) {
        self.spent_after = self.last_ns;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strategies_read_back_as_written_and_bad_ones_say_why() {
        for text in ["block", "spin:1", "spin:250", "spin:100000"] {
            let s: WaitStrategy = text.parse().unwrap();
            assert_eq!(s.to_string(), text);
        }
        assert_eq!(
            "spin:250".parse::<WaitStrategy>(),
            Ok(WaitStrategy::Spin { window_us: 250 })
        );
        for (text, reason) in [
            ("poll", "unknown strategy"),
            ("spin:", "the window is not a whole number"),
            ("spin:-5", "the window is not a whole number"),
            ("spin:0", "the window is out of range"),
            ("spin:100001", "the window is out of range"),
        ] {
            let e = text.parse::<WaitStrategy>().unwrap_err();
            assert_eq!(e.reason, reason, "{text}");
            assert!(e.to_string().contains(text), "{e}");
        }
    }

    #[test]
    fn the_window_opens_around_the_next_periodic_arrival_once_per_sample() {
        let mut c = ArrivalClock::default();
        assert_eq!(c.window(1_000), None, "no arrival yet");
        c.arrived(10_000_000);
        assert_eq!(c.window(1_000), None, "no period yet");
        c.arrived(43_333_333);
        let period = 33_333_333;
        assert_eq!(
            c.window(500_000),
            Some((43_333_333 + period - 500_000, 43_333_333 + period + 500_000))
        );
        c.spend();
        assert_eq!(c.window(500_000), None, "spent until the next sample");
        c.arrived(76_666_666);
        assert!(c.window(500_000).is_some());
    }

    #[test]
    fn with_capture_stamps_the_window_is_the_next_capture_plus_the_mean_delay() {
        let mut c = ArrivalClock::default();
        let period = 33_333_333;
        // Captures on the clock, delays to this stage of 3.0 and 4.0 ms in turn.
        let mut last_arrival = 0;
        for k in 0..40u64 {
            let capture = 1_000_000_000 + k * period;
            last_arrival = capture + if k % 2 == 0 { 3_000_000 } else { 4_000_000 };
            c.arrived(last_arrival);
            c.captured(Some(capture));
        }
        let last_capture = 1_000_000_000 + 39 * period;
        let (start, end) = c.window(100_000).unwrap();
        let expected = (start + end) / 2;
        // The mean delay (3.5 ms, smoothed) after the next capture; the arrivals alone would
        // put it one period after the last arrival, 4 ms after its capture.
        let delay = expected - (last_capture + period);
        assert!(
            (3_300_000..3_700_000).contains(&delay),
            "{delay} after the next capture"
        );
        assert_ne!(expected, last_arrival + period);
        // An arrival whose sample the stage did not take (the input still holds the last
        // stamp), or one without a stamp, falls back to the arrivals.
        c.arrived(last_arrival + period);
        c.captured(Some(last_capture));
        let (start, end) = c.window(0).unwrap();
        assert!(
            start.abs_diff(last_arrival + 2 * period) < 200_000,
            "a stale stamp: {start} {end}"
        );
        c.captured(None);
        let (start, end) = c.window(0).unwrap();
        assert_eq!(start, end);
        assert!(
            start.abs_diff(last_arrival + 2 * period) < 200_000,
            "{start}"
        );
    }

    #[test]
    fn a_long_gap_is_not_taken_for_the_period() {
        let mut c = ArrivalClock::default();
        c.arrived(0);
        c.arrived(33_000_000);
        c.arrived(5_033_000_000);
        let (start, end) = c.window(0).unwrap();
        assert_eq!((start, end), (5_066_000_000, 5_066_000_000));
    }

    #[test]
    fn the_period_follows_a_changed_rate_smoothly() {
        let mut c = ArrivalClock::default();
        let mut t = 0;
        c.arrived(t);
        for _ in 0..5 {
            t += 40_000_000;
            c.arrived(t);
        }
        for _ in 0..40 {
            t += 20_000_000;
            c.arrived(t);
        }
        let (start, _) = c.window(0).unwrap();
        let period = start - t;
        assert!(
            (20_000_000..20_100_000).contains(&period),
            "settled on the new period: {period}"
        );
    }
}
