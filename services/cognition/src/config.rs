//! Configuration of the cognition stage. Every threshold, window, margin and weight the paper
//! leaves open is a field here, with its default and the reason for it (docs/cognition.md has
//! the long form). The pipeline file's `[stages.cognition.config]` table arrives as the
//! `[stage]` section and deserialises into [`CognitionConfig`].

use serde::{Deserialize, Serialize};

/// The rule base of the RRM (paper, Results, "Experiment setting": CEL(Rule1), CEL(Rule2),
/// CEL(Rules); EL(EA+SI) has none).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
pub enum RuleSet {
    /// EL(EA+SI): the ACM still classifies and reports, but the mode stays NORMAL.
    #[serde(rename = "none")]
    None,
    /// CEL(Rule1): prolonged occlusion is handled, intense interference only reported.
    #[serde(rename = "rule1")]
    RuleOne,
    /// CEL(Rule2): intense interference is handled, prolonged occlusion only reported.
    #[serde(rename = "rule2")]
    RuleTwo,
    /// CEL(Rules): both.
    #[default]
    #[serde(rename = "both")]
    Both,
}

impl RuleSet {
    pub fn has_rule_one(self) -> bool {
        matches!(self, RuleSet::RuleOne | RuleSet::Both)
    }
    pub fn has_rule_two(self) -> bool {
        matches!(self, RuleSet::RuleTwo | RuleSet::Both)
    }
}

/// Which way Rule 1 passes the occluder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RouteChoice {
    /// The cheaper of "over" and "around", counted in actions (ties go over, as in the
    /// paper's Results: "fly directly over the obstructions").
    #[default]
    Auto,
    /// Always climb above the obstacle (when the ceiling allows).
    Over,
    /// Always go around the obstacle's boundary circle.
    Around,
    /// Fly over the occluder and watch where the target must come out: climb to
    /// `rule_one.watch_altitude_m` while keeping the target's predicted position (last
    /// sighting moved along its heading) at the image centre, so the whole stretch it may
    /// walk hidden stays in view.
    Watch,
}

/// Where perception's range (`rule_one.watch_belief_range_near_m` / `_far_m`) counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BeliefRangeUse {
    /// In the thinning and in the watch's framing.
    #[default]
    Both,
    /// Only in the thinning: an empty map rules a far place out less, and the watch frames
    /// the belief as before.
    Thinning,
    /// Only in the framing: the watch counts a far particle as unseen, and the thinning is
    /// the same at every range.
    Framing,
}

/// The whole stage configuration.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct CognitionConfig {
    /// Rule base: "none" | "rule1" | "rule2" | "both". Default "both" (CEL(Rules)).
    pub rules: RuleSet,
    /// Camera rate used to turn frames into seconds (C_t, heading speed). Default 30 (the
    /// pod's 30 fps, paper, real-world experiments).
    pub frame_rate_hz: f32,
    pub acm: AcmConfig,
    pub rule_one: RuleOneConfig,
    pub rule_two: RuleTwoConfig,
    pub aem: AemConfig,
    pub safety: SafetyConfig,
    pub cof: CofConfig,
}

impl Default for CognitionConfig {
    fn default() -> Self {
        CognitionConfig {
            rules: RuleSet::Both,
            frame_rate_hz: 30.0,
            acm: AcmConfig::default(),
            rule_one: RuleOneConfig::default(),
            rule_two: RuleTwoConfig::default(),
            aem: AemConfig::default(),
            safety: SafetyConfig::default(),
            cof: CofConfig::default(),
        }
    }
}

/// Anomaly cognition (paper, Methods, COF: the state categorisation with sums of M over a
/// window t..t+n).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct AcmConfig {
    /// Consecutive frames of an all-zero raw map before the state is prolonged occlusion.
    /// Default 300: the paper's "complete obstruction ... for more than 10 s" at 30 fps.
    pub occlusion_window_frames: u32,
    /// A map cell counts as zero at or below this value. Default 1e-6 (perception writes exact
    /// zeros below its similarity threshold; this only absorbs rounding).
    pub zero_epsilon: f32,
    /// n of the paper's sum over t..t+n: frames over which cumulative similarities are summed
    /// to decide whether one peak dominates. Default 15 (0.5 s): long enough to ride out a
    /// single-frame flicker, short enough to react within a second.
    pub interference_window_frames: u32,
    /// No peak dominates (intense interference) when the runner-up's windowed similarity is at
    /// least this fraction of the leader's. Default 0.9: the paper calls interference
    /// "intense" above 90 % similarity between target and distractor (Methods, Rule 2).
    pub intense_similarity_ratio: f32,
    /// The leader must also exceed the runner-up by this much (window mean, cumulative
    /// similarity units) to dominate. Default 0.02: keeps two near-equal weak peaks from
    /// counting as dominance by rounding.
    pub dominance_margin: f32,
    /// Tracked peaks with a cumulative similarity below this are noise and ignored.
    /// Default 0.05.
    pub min_peak_cumulative: f32,
    /// Interference needs a target to lose: it is only recognised after some peak has
    /// dominated in this episode. Default true (paper: Rule 2 applies "when the task target
    /// is lost due to intense interference"); false flags ambiguous maps from the first frame.
    pub interference_requires_lock: bool,
    /// A tracked peak's value is its cumulative similarity times the memory's dominance
    /// factor (`TrackedPeak::dominance`, (P / P_max)^kappa): a look-alike that has just walked
    /// into view does not contest the track the memory has followed longest. Default true;
    /// false reads the cumulative similarity alone (the session-2 behaviour, which recognised
    /// interference whenever a look-alike scored like the target for half a second).
    pub weight_by_dominance: bool,
    /// Interference also needs the target to have lost its lead: the window's leader is not
    /// the peak that last dominated (paper, Methods, Rule 2: "when the task target is lost due
    /// to intense interference"; Fig. 6a: the true peak drops while pseudo-peaks rise). A
    /// locked target that still leads a contested window is tracked, not lost. Default true.
    pub interference_requires_lead_change: bool,
    /// The target gate (an addition to the paper, docs/cognition.md, "The target gate"): a
    /// tracked peak is the target only within this radius, metres, of where cognition expects
    /// the target (its last confident position moved along its velocity). When the gate holds
    /// no peak for `occlusion_window_frames` the state is prolonged occlusion even though the
    /// map shows look-alikes elsewhere: the target went under cover and a distractor took the
    /// lead. Default 0: off, the paper's criterion (an all-zero map) alone.
    pub target_gate_m: f32,
    /// The gate widens by this much per second the target has not been seen (it walks on
    /// under cover). Default 1.5 m/s.
    pub target_gate_growth_mps: f32,
    /// The gate never grows beyond this radius, metres. Default 15.
    pub target_gate_max_m: f32,
    /// The gate's circle is moved along the target's velocity from its last confident
    /// position (at most `rule_one.target_lead_max_m`). Off, it stays on that position: the
    /// circle is then the ground the target can have reached, whatever way it turned.
    /// Default true.
    pub target_gate_lead: bool,
    /// Identity by similarity (an addition to the paper, docs/cognition.md, "What holds the
    /// lead when CEL(Rules) fails"): below `identity_max_altitude_m`, a tracked peak is the
    /// target only if the fused map at its image block (or a neighbour) is at least this.
    /// A look-alike scores lower than the target there (p50 0.88 against 0.97 at 12 m).
    /// Default 0: off.
    pub identity_min_similarity: f32,
    /// The identity check applies only below this altitude, metres (from 14 m up the target
    /// and what else leads score alike). Default 14.
    pub identity_max_altitude_m: f32,
    /// The identity check rejects a peak only after it failed it this many frames in a row
    /// (a moment's dip of the target's own block is not a look-alike). Default 1: at once.
    pub identity_window_frames: u32,
    /// With a value N > 0 the identity check compares, instead of the frame's own value, a
    /// track's running mean over its last N frames below `identity_max_altitude_m` (the mean
    /// of what it showed so far while it is younger): a peak that flickers around the level
    /// (a look-alike at 0.85-0.93) fails it, the target's own dips (p5 0.89, p50 0.97) do
    /// not. The means are forgotten whenever the UAV is above the altitude. Default 0: the
    /// frame's value.
    pub identity_mean_frames: u32,
    /// Known distractors (an addition to the paper, docs/cognition.md, "Known distractors"):
    /// while the target is confidently tracked inside the gate, every other tracked peak at
    /// least this far from it, metres, is remembered for the episode as a distractor and is
    /// never taken for the target again (the memory's track ids are stable). Needs the gate.
    /// Default 0: off.
    pub distractor_separation_m: f32,
    /// Refused distractors (an addition to the paper, docs/cognition.md, "Refused look-alikes"):
    /// a tracked peak the gate refuses (outside its circle, or where its belief has ruled the
    /// target out) on this many frames in a row is remembered for the episode as a distractor,
    /// as `distractor_separation_m` remembers one seen beside the target: the gate widening
    /// later, or the belief walking onto it, does not make it the target. Needs the gate.
    /// Default 0: off.
    pub distractor_refused_frames: u32,
    /// The search belief of the gate (an addition to the paper, docs/cognition.md): from the
    /// frame after the last confident sighting, this many particles walk on from it as a
    /// pedestrian walks, and every frame that shows open ground with nothing found there thins
    /// them (`rules::Belief`). A tracked peak inside the circle is still not the target where
    /// the belief holds too little: less than `target_gate_belief_density` x r^2 / (r^2 +
    /// spread^2) within r = `target_gate_belief_m` + one block's ground size of it. Needs the
    /// gate. Default 0: off.
    pub target_gate_belief_particles: u32,
    /// Default 1 m.
    pub target_gate_belief_m: f32,
    /// Default 0.1.
    pub target_gate_belief_density: f32,
    /// The gate's belief draws one particle a frame anew anywhere the target could have
    /// reached since it was last seen, so a place the sample missed is ruled out only by
    /// frames that watched it (`rules::Belief`). Default true.
    pub target_gate_belief_inject: bool,
    /// The gate's belief starts from the last frame a peak inside the gate was taken for the
    /// target (`AcmFrame::target`), not only from the last confident sighting: among
    /// look-alikes the target is often in the gate without dominating the frame, and a belief
    /// walking on from an older sighting would rule it out where it stands. Default false.
    pub target_gate_belief_from_gated: bool,
    /// The gate's belief, begun while a watch's belief is carried on
    /// (`rule_one.watch_belief_carry_share`), draws this share of its particles from it: a
    /// target coming out where the last watch had it is not refused for a look-alike the UAV
    /// followed since. Default 0: off.
    pub target_gate_belief_carry_share: f32,
    /// The gate's belief releases a cover's mass as the watch's does
    /// (`rule_one.watch_belief_dwell_mps`, when that is on). Default true.
    pub target_gate_belief_dwell: bool,
}

impl Default for AcmConfig {
    fn default() -> Self {
        AcmConfig {
            occlusion_window_frames: 300,
            zero_epsilon: 1e-6,
            interference_window_frames: 15,
            intense_similarity_ratio: 0.9,
            dominance_margin: 0.02,
            min_peak_cumulative: 0.05,
            interference_requires_lock: true,
            weight_by_dominance: true,
            interference_requires_lead_change: true,
            target_gate_m: 0.0,
            target_gate_growth_mps: 1.5,
            target_gate_max_m: 15.0,
            target_gate_lead: true,
            identity_min_similarity: 0.0,
            identity_max_altitude_m: 14.0,
            identity_window_frames: 1,
            identity_mean_frames: 0,
            distractor_separation_m: 0.0,
            distractor_refused_frames: 0,
            target_gate_belief_particles: 0,
            target_gate_belief_m: 1.0,
            target_gate_belief_density: 0.1,
            target_gate_belief_inject: true,
            target_gate_belief_from_gated: false,
            target_gate_belief_carry_share: 0.0,
            target_gate_belief_dwell: true,
        }
    }
}

/// Rule 1: prolonged occlusion (paper, Methods, "Predefined expert rules in the RRM").
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuleOneConfig {
    /// "auto" | "over" | "around". Default "auto".
    pub route: RouteChoice,
    /// The occluder is the obstacle nearest to the target's last known position, if its
    /// boundary is within this distance of it, metres. Default 15.
    pub occluder_search_radius_m: f32,
    /// Extra clearance added to the obstacle radius r for the path around it, metres.
    /// Default 2 (twice the safety margin, so the path never grazes the safety check).
    pub boundary_margin_m: f32,
    /// Height above the obstacle top for the route over it, metres. Default 3.
    pub over_margin_m: f32,
    /// Arc discretisation of the path around the boundary, degrees. Default 20.
    pub arc_step_deg: f32,
    /// Bounds of the viewing distance (ground distance from the UAV to the target), metres.
    /// The ideal is the distance at which the target sits at the image centre,
    /// altitude / tan(camera pitch). Defaults 4 and 30.
    pub standoff_min_m: f32,
    pub standoff_max_m: f32,
    /// Viewing distance used when the camera pitch is unusable, metres. Default 10.
    pub standoff_default_m: f32,
    /// The far-side viewpoint looking away from the occluder is used only when the target is
    /// at least this multiple of the camera's nearest visible ground distance ahead;
    /// otherwise the UAV goes beyond the target and looks back. Default 1.25.
    pub near_view_factor: f32,
    /// Largest distance the target is predicted to have moved along its heading while
    /// hidden, metres. Default 6.
    pub target_lead_max_m: f32,
    /// Below this estimated speed the target is treated as standing still, m/s. Default 0.2.
    pub heading_min_speed_mps: f32,
    /// Frames of landmark history used to estimate the target's heading. Default 60 (2 s).
    pub heading_window_frames: u32,
    /// Without an obstacle map (or no occluder near the target) Rule 1 climbs to this height,
    /// metres (clamped below the flight ceiling). Default 30.
    pub safe_height_m: f32,
    /// A waypoint is reached within this horizontal distance, metres. Default 0.5 (the
    /// 8-direction moves of 0.15 m always converge into it).
    pub waypoint_reach_m: f32,
    /// Route "watch": the altitude to climb to, metres (clamped below the flight ceiling).
    /// Default 30: at the default 50 degree pitch the image then covers the ground from 8 m
    /// to 64 m ahead, more than a target walks in 20 s hidden.
    pub watch_altitude_m: f32,
    /// Route "watch": how long the prediction follows the last heading before it holds,
    /// seconds. Default 4 (a route turns every 10-15 m: 8-12 s of walking).
    pub watch_horizon_s: f32,
    /// Route "watch": the farthest the prediction moves from the last sighting, metres.
    /// Default none: `target_lead_max_m`, which also bounds the target gate's centre.
    pub watch_lead_max_m: Option<f32>,
    /// Route "watch": a target seen again and then unseen for this long, seconds, sends the
    /// watch back up to `watch_altitude_m` to watch for it from its last sighting. Default 0:
    /// never (the watch stays at the altitude it came down to).
    pub watch_rearm_s: f32,
    /// Route "watch": once the target is seen again, the watch follows it back down and hands
    /// back within this height above the altitude Rule 1 took over at, metres. Default 1.
    pub watch_return_tolerance_m: f32,
    /// Route "watch": a target hidden under a chain of touching obstacles (a roofed passage,
    /// a row of trees) is predicted to walk along the chain at its estimated speed to the far
    /// end, with neither `watch_horizon_s` nor the lead cap (`rules::CoverPath`). Default
    /// false.
    pub watch_follow_cover: bool,
    /// The chain starts at the obstacle nearest the last sighting if its boundary is within
    /// this distance of it, metres. Default 3.
    pub watch_cover_reach_m: f32,
    /// Two obstacles are links of one chain when their boundaries are at most this far
    /// apart, metres. Default 1.
    pub watch_cover_gap_m: f32,
    /// A link turns at most this far from the previous one, degrees. Default 85: a roofed
    /// passage of 8 m boxes turns a street corner in one link of up to about 80 degrees.
    pub watch_cover_turn_deg: f32,
    /// The cover path goes on this far past the cover's far end along its last link, metres
    /// (the target walks on once it is out). Default 0.
    pub watch_cover_beyond_m: f32,
    /// Route "watch": a search belief of this many particles replaces the prediction once the
    /// target has been unseen for half a second: they walk as a pedestrian walks, and a frame
    /// that shows open ground where perception found nothing thins them there; the watch keeps
    /// as much of what survives in view as it can (`rules::Belief`). Default 0: off. At most
    /// 256.
    pub watch_belief_particles: u32,
    /// The watch counts a particle in the image that an obstacle hides from the viewpoint
    /// (under its footprint, or behind it) as out of view, so it picks the views with a clear
    /// line of sight to where the target may come out. Default false.
    pub watch_belief_sightlines: bool,
    /// ... and of those views, also the ones a tree's canopy blocks (as
    /// `watch_belief_canopies` models a tree). Default false: only buildings count.
    pub watch_belief_sightlines_trees: bool,
    /// Both beliefs model a tree as the simulator's world has it, a canopy ball of the
    /// obstacle's radius under its top, not a cylinder from the ground: the ground beside and
    /// behind a tree, seen under its canopy, is ruled out by an empty map, so the mass does
    /// not gather in the long shadows a cylinder casts from the watch's altitude
    /// (docs/cognition.md, "Where the watch's belief sits, and carrying it over a
    /// hand-back"). Default false: cylinders.
    pub watch_belief_canopies: bool,
    /// The chance per frame that perception finds a visible target from the watch (how much
    /// an empty map at a visible particle counts against it). Default 0.15.
    pub watch_belief_detect: f32,
    /// Mean time between a particle's turns, seconds. Default 8.
    pub watch_belief_turn_s: f32,
    /// How far perception finds the target, metres of slant range from the camera: up to
    /// `watch_belief_range_near_m` as `watch_belief_detect` says, falling linearly to nothing
    /// at `watch_belief_range_far_m`. An empty map thins a particle only as much as it could
    /// have been seen, and the watch counts a particle in the image beyond the range as good
    /// as out of view (so it comes closer, or lower, to see there). Measured on the tuning
    /// set's runs: the memory's lead is on a visible target in 98 % of frames within 20 m,
    /// 61 % at 35-40 m, 42 % at 45-50 m, 1 % beyond 60 m (docs/cognition.md). Default 0 for
    /// both: off, every range counts the same.
    pub watch_belief_range_near_m: f32,
    pub watch_belief_range_far_m: f32,
    /// Where that range counts: "both" (default), "thinning" or "framing".
    pub watch_belief_range_use: BeliefRangeUse,
    /// A sighting does not throw the search belief away: it is kept, walked and thinned
    /// beside the sighting, and when the target is lost again this share of the new belief's
    /// particles is drawn from it (the rest start at the sighting, as before). A look-alike
    /// taken for the target then costs the watch less of what it knew. Default 0: off, a
    /// sighting starts the belief afresh.
    pub watch_belief_keep_share: f32,
    /// The search belief outlives its watch: when a watch ends (the AEM hands back or gives
    /// up, or Rule 1 escalates to Rule 2) its belief from before the last sighting goes on
    /// being walked and thinned by every frame for `watch_belief_carry_s`, and a watch begun
    /// meanwhile draws this share of its particles from it. A hand-back on a look-alike then
    /// no longer makes the next watch start only from where the look-alike led the UAV
    /// (docs/cognition.md, "Where the watch's belief sits, and carrying it over a hand-back").
    /// Default 0: off, each watch starts afresh.
    pub watch_belief_carry_share: f32,
    /// How long a carried belief is kept, seconds after its watch ended.
    pub watch_belief_carry_s: f32,
    /// A target does not stay behind one obstacle for good: it walks on, at about this
    /// speed, m/s. A particle that has stayed hidden in the image by the same obstacle for
    /// longer than a walker at this speed takes to cross the obstacle and the ground its top
    /// hides behind it, plus `watch_belief_dwell_pause_s`, is moved out to where a walker
    /// that left it at some time in that stay would be, for the next frames to judge: the
    /// mass on the covers in view is released once the target must have left them, and not
    /// before (docs/cognition.md, "A cover's time"). Both beliefs use it (the
    /// gate's unless `acm.target_gate_belief_dwell` is false). Default 0: off, a hidden
    /// particle keeps its weight however long it stays.
    pub watch_belief_dwell_mps: f32,
    /// The pauses a target may make behind one obstacle, seconds. Default 4 (the scenarios
    /// pause 1-3 s at a waypoint).
    pub watch_belief_dwell_pause_s: f32,
}

impl Default for RuleOneConfig {
    fn default() -> Self {
        RuleOneConfig {
            route: RouteChoice::Auto,
            occluder_search_radius_m: 15.0,
            boundary_margin_m: 2.0,
            over_margin_m: 3.0,
            arc_step_deg: 20.0,
            standoff_min_m: 4.0,
            standoff_max_m: 30.0,
            standoff_default_m: 10.0,
            near_view_factor: 1.25,
            target_lead_max_m: 6.0,
            heading_min_speed_mps: 0.2,
            heading_window_frames: 60,
            safe_height_m: 30.0,
            waypoint_reach_m: 0.5,
            watch_altitude_m: 30.0,
            watch_horizon_s: 4.0,
            watch_lead_max_m: None,
            watch_rearm_s: 0.0,
            watch_return_tolerance_m: 1.0,
            watch_follow_cover: false,
            watch_cover_reach_m: 3.0,
            watch_cover_gap_m: 1.0,
            watch_cover_turn_deg: 85.0,
            watch_cover_beyond_m: 0.0,
            watch_belief_particles: 0,
            watch_belief_sightlines: false,
            watch_belief_sightlines_trees: false,
            watch_belief_canopies: false,
            watch_belief_detect: 0.15,
            watch_belief_turn_s: 8.0,
            watch_belief_range_near_m: 0.0,
            watch_belief_range_far_m: 0.0,
            watch_belief_range_use: BeliefRangeUse::Both,
            watch_belief_keep_share: 0.0,
            watch_belief_carry_share: 0.0,
            watch_belief_carry_s: 10.0,
            watch_belief_dwell_mps: 0.0,
            watch_belief_dwell_pause_s: 4.0,
        }
    }
}

/// How Rule 2 reacquires the target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RuleTwoRoute {
    /// The paper's Rule 2: back along the recorded path to the landmark, face where the target
    /// stood and search there.
    #[default]
    Retrace,
    /// Stay with the target's estimate instead of flying back: keep the strongest peak inside
    /// the target gate (or, with none, the last confident sighting moved along its heading) at
    /// the image centre, from `rule_two.watch_climb_m` above the altitude the rule took over
    /// at, until that peak dominates again (docs/cognition.md, "Rule 2: watch").
    Watch,
}

/// Rule 2: intense interference (paper, Methods, "Predefined expert rules in the RRM").
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuleTwoConfig {
    /// "retrace" (the paper's, default) or "watch".
    pub route: RuleTwoRoute,
    /// Rule 2 takes over when the ACM recognises interference in a normal state. With false it
    /// acts only when Rule 1 escalates to it (`aem.escalate`), and interference in a normal
    /// state is left to the policy, as without Rule 2. Default true.
    pub on_interference: bool,
    /// Route "watch": climb this far above the altitude Rule 2 took over at while the target
    /// is not told apart, metres. Default 0.
    pub watch_climb_m: f32,
    /// The UAV's own path is recorded as a breadcrumb whenever it moved this far, metres.
    /// Default 1.
    pub breadcrumb_spacing_m: f32,
    /// Cut corners of the recorded path where the straight line is clear of every obstacle
    /// (needs the obstacle map). Default true.
    pub shortcut: bool,
    /// The search at the landmark sweeps the heading left and right, widening by this much
    /// every sweep, degrees. Default 30.
    pub search_sweep_step_deg: f32,
    /// Widest sweep, degrees either side. Default 180 (a full look around).
    pub search_sweep_max_deg: f32,
    /// A prolonged absence of the target in which at least this share of the frames showed
    /// peaks on the map, none of them the target (look-alikes the gate refused), is the
    /// paper's "interfered with by similar distractors and eventually lost": Rule 2 takes it,
    /// not Rule 1, and Rule 2 hands over to Rule 1 only once the share falls below it
    /// (docs/cognition.md, "Rule 2 for a target lost among look-alikes"). 0 (default): off,
    /// every prolonged absence is Rule 1's.
    pub lost_among_look_alikes_share: f32,
}

impl Default for RuleTwoConfig {
    fn default() -> Self {
        RuleTwoConfig {
            route: RuleTwoRoute::Retrace,
            on_interference: true,
            watch_climb_m: 0.0,
            breadcrumb_spacing_m: 1.0,
            shortcut: true,
            search_sweep_step_deg: 30.0,
            search_sweep_max_deg: 180.0,
            lost_among_look_alikes_share: 0.0,
        }
    }
}

/// Anomaly elimination (paper, Results, AEM; Methods, the correction function delta).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct AemConfig {
    /// theta of the correction function: recovery needs the cumulative similarity to exceed
    /// it (and the value before the rule). Default 0.5, in the memory's cumulative units.
    pub theta: f32,
    /// Consecutive frames the recovery test must pass. Default 1: the windowed ACM already
    /// smooths, and every extra frame is a frame the policy does not fly.
    pub confirm_frames: u32,
    /// Frames Rule 1 may run before escalating to Rule 2 (or giving up). Default 150 (5 s):
    /// measured on training-2, the landmark search of Rule 2 reacquires what Rule 1's far-side
    /// viewpoint does not (5 of 27 anomalies against 0 of 31 with 450; docs/cognition.md).
    pub rule_one_max_frames: u32,
    /// Frames Rule 2 may run before giving up. Default 450 (15 s).
    pub rule_two_max_frames: u32,
    /// Frames one anomaly may be handled in total, across escalation. Default 900 (30 s).
    pub give_up_frames: u32,
    /// Rule 1 escalates to Rule 2 (back to the landmark) when its budget runs out or the map
    /// shows interference, if Rule 2 is in the rule set. Default true.
    pub escalate: bool,
    /// With `escalate`, interference seen while Rule 1 acts hands over to Rule 2 too (not
    /// only Rule 1's budget running out). Default true.
    pub escalate_on_interference: bool,
    /// After giving up, the policy flies for at least this many frames before a rule may
    /// take over again. Default 300 (10 s).
    pub cooldown_frames: u32,
    /// While Rule 1's watch is bringing a target it has seen again back down to hand it back
    /// (`rules::Watch::reacquired`), its budgets (`rule_one_max_frames`, `give_up_frames`) run
    /// over by up to this many frames, so that a target found late is handed back at the
    /// altitude the network flies, not given up at the watch's. Default 0: no grace.
    pub return_grace_frames: u32,
    /// After the AEM gave up on an anomaly a watch handled, while the policy flies more than
    /// `rule_one.watch_return_tolerance_m` above the altitude that watch took over at: the
    /// first frame the target is seen (normal, leading, inside the gate) Rule 1's watch takes
    /// over again, keeps the target centred and brings the UAV back down to that altitude
    /// before it hands back, as on a recovery; it gives up after this many frames, or once
    /// the target is lost for `rule_one.watch_rearm_s` (with a re-arm of 0, only the frames
    /// end it). One descent per give-up, no cool-down after it. A watch begun while the UAV
    /// is still up there also returns to the altitude of the given-up one. Only with
    /// `rule_one.route = "watch"`. Default 0: off (the policy flies from wherever the give-up
    /// left the UAV).
    pub descend_after_give_up_frames: u32,
}

impl Default for AemConfig {
    fn default() -> Self {
        AemConfig {
            theta: 0.5,
            confirm_frames: 1,
            rule_one_max_frames: 150,
            rule_two_max_frames: 450,
            give_up_frames: 900,
            escalate: true,
            escalate_on_interference: true,
            cooldown_frames: 300,
            return_grace_frames: 0,
            descend_after_give_up_frames: 0,
        }
    }
}

/// The per-step safety check of rule actions.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Distance kept from the flight bounds, metres. Default 1.
    pub bounds_margin_m: f32,
    /// Clearance kept from obstacle cylinders (radius and height), metres. Default 1.
    pub obstacle_margin_m: f32,
    /// Lowest altitude a rule may fly, metres. Default 2.
    pub min_altitude_m: f32,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            bounds_margin_m: 1.0,
            obstacle_margin_m: 1.0,
            min_altitude_m: 2.0,
        }
    }
}

/// Weights of the categorical objective function (paper, Methods, "The categorical objective
/// function"). Costs are in their natural units (instances, seconds, metres); the defaults
/// make 1 instance ~ 10 s ~ 10 m.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct CofConfig {
    /// gamma of J_n. Default 0.99.
    pub gamma: f32,
    /// T of J_n, in normal frames. Default 1500 (50 s).
    pub horizon_frames: u32,
    /// eta_int, gamma_int: J_int = eta_int R_int - gamma_int C_int. Defaults 1, 1.
    pub eta_int: f32,
    pub gamma_int: f32,
    /// eta_ocl, gamma_ocl: J_ocl = eta_ocl R_ocl - gamma_ocl C_ocl. Defaults 1, 1.
    pub eta_ocl: f32,
    pub gamma_ocl: f32,
    /// [mu_int(1), mu_int(2), mu_int(3)] weighting C_res, C_t, C_e. Default [1, 0.1, 0.1].
    pub mu_int: [f32; 3],
    /// [mu_ocl(1), mu_ocl(2), mu_ocl(3)]. Default [1, 0.1, 0.1].
    pub mu_ocl: [f32; 3],
    /// [lambda_int(1), lambda_int(2)] weighting R^c and R^s. Default [1, 0.1].
    pub lambda_int: [f32; 2],
    /// lambda_ocl(1) weighting R^s. Default 0.1.
    pub lambda_ocl: f32,
    /// R_r, the fundamental reward of a successful recovery. Default 1.
    pub recovery_reward: f32,
    /// e used while no target is observed, metres. Default 5.
    pub error_unobserved_m: f32,
    /// e at which the tracking quality e^- = 1 - e / e_max reaches 0, metres. Default 10.
    pub error_max_m: f32,
    /// t_tra counts at most this long in R^s, seconds. Default 10.
    pub stability_horizon_s: f32,
}

impl Default for CofConfig {
    fn default() -> Self {
        CofConfig {
            gamma: 0.99,
            horizon_frames: 1500,
            eta_int: 1.0,
            gamma_int: 1.0,
            eta_ocl: 1.0,
            gamma_ocl: 1.0,
            mu_int: [1.0, 0.1, 0.1],
            mu_ocl: [1.0, 0.1, 0.1],
            lambda_int: [1.0, 0.1],
            lambda_ocl: 0.1,
            recovery_reward: 1.0,
            error_unobserved_m: 5.0,
            error_max_m: 10.0,
            stability_horizon_s: 10.0,
        }
    }
}

/// A configuration value out of its range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("cognition config: {field} = {value}: {reason}")]
pub struct ConfigError {
    pub field: &'static str,
    pub value: String,
    pub reason: &'static str,
}

/// Largest windows the stage accepts (they size preallocated buffers).
pub const MAX_INTERFERENCE_WINDOW: u32 = 600;
pub const MAX_HEADING_WINDOW: u32 = 600;

fn check(
    ok: bool,
    field: &'static str,
    value: impl ToString,
    reason: &'static str,
) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError {
            field,
            value: value.to_string(),
            reason,
        })
    }
}

fn positive(field: &'static str, v: f32) -> Result<(), ConfigError> {
    check(v.is_finite() && v > 0.0, field, v, "must be finite and > 0")
}

fn share(field: &'static str, v: f32) -> Result<(), ConfigError> {
    check(
        v.is_finite() && (0.0..=1.0).contains(&v),
        field,
        v,
        "must be a share in [0, 1]",
    )
}

fn non_negative(field: &'static str, v: f32) -> Result<(), ConfigError> {
    check(
        v.is_finite() && v >= 0.0,
        field,
        v,
        "must be finite and >= 0",
    )
}

impl CognitionConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("frame_rate_hz", self.frame_rate_hz)?;
        let a = &self.acm;
        check(
            a.occlusion_window_frames >= 1,
            "acm.occlusion_window_frames",
            a.occlusion_window_frames,
            "must be >= 1",
        )?;
        non_negative("acm.zero_epsilon", a.zero_epsilon)?;
        check(
            (1..=MAX_INTERFERENCE_WINDOW).contains(&a.interference_window_frames),
            "acm.interference_window_frames",
            a.interference_window_frames,
            "must be in 1..=600",
        )?;
        check(
            a.intense_similarity_ratio.is_finite()
                && a.intense_similarity_ratio > 0.0
                && a.intense_similarity_ratio <= 1.0,
            "acm.intense_similarity_ratio",
            a.intense_similarity_ratio,
            "must be in (0, 1]",
        )?;
        non_negative("acm.dominance_margin", a.dominance_margin)?;
        non_negative("acm.min_peak_cumulative", a.min_peak_cumulative)?;
        non_negative("acm.target_gate_m", a.target_gate_m)?;
        non_negative("acm.target_gate_growth_mps", a.target_gate_growth_mps)?;
        non_negative("acm.target_gate_max_m", a.target_gate_max_m)?;
        non_negative("acm.identity_min_similarity", a.identity_min_similarity)?;
        non_negative("acm.identity_max_altitude_m", a.identity_max_altitude_m)?;
        non_negative("acm.distractor_separation_m", a.distractor_separation_m)?;
        check(
            a.target_gate_belief_particles as usize <= crate::rules::MAX_BELIEF_PARTICLES,
            "acm.target_gate_belief_particles",
            a.target_gate_belief_particles,
            "must be at most 256",
        )?;
        non_negative("acm.target_gate_belief_m", a.target_gate_belief_m)?;
        non_negative(
            "acm.target_gate_belief_density",
            a.target_gate_belief_density,
        )?;
        share(
            "acm.target_gate_belief_carry_share",
            a.target_gate_belief_carry_share,
        )?;
        let r = &self.rule_one;
        non_negative(
            "rule_one.occluder_search_radius_m",
            r.occluder_search_radius_m,
        )?;
        non_negative("rule_one.boundary_margin_m", r.boundary_margin_m)?;
        non_negative("rule_one.over_margin_m", r.over_margin_m)?;
        check(
            r.arc_step_deg.is_finite() && r.arc_step_deg >= 1.0 && r.arc_step_deg <= 90.0,
            "rule_one.arc_step_deg",
            r.arc_step_deg,
            "must be in [1, 90]",
        )?;
        positive("rule_one.standoff_min_m", r.standoff_min_m)?;
        check(
            r.standoff_max_m.is_finite() && r.standoff_max_m >= r.standoff_min_m,
            "rule_one.standoff_max_m",
            r.standoff_max_m,
            "must be >= standoff_min_m",
        )?;
        positive("rule_one.standoff_default_m", r.standoff_default_m)?;
        check(
            r.near_view_factor.is_finite() && r.near_view_factor >= 1.0,
            "rule_one.near_view_factor",
            r.near_view_factor,
            "must be >= 1",
        )?;
        non_negative("rule_one.target_lead_max_m", r.target_lead_max_m)?;
        if let Some(m) = r.watch_lead_max_m {
            non_negative("rule_one.watch_lead_max_m", m)?;
        }
        non_negative("rule_one.heading_min_speed_mps", r.heading_min_speed_mps)?;
        check(
            (2..=MAX_HEADING_WINDOW).contains(&r.heading_window_frames),
            "rule_one.heading_window_frames",
            r.heading_window_frames,
            "must be in 2..=600",
        )?;
        positive("rule_one.safe_height_m", r.safe_height_m)?;
        positive("rule_one.waypoint_reach_m", r.waypoint_reach_m)?;
        positive("rule_one.watch_altitude_m", r.watch_altitude_m)?;
        non_negative("rule_one.watch_cover_reach_m", r.watch_cover_reach_m)?;
        non_negative("rule_one.watch_cover_gap_m", r.watch_cover_gap_m)?;
        non_negative("rule_one.watch_cover_beyond_m", r.watch_cover_beyond_m)?;
        check(
            r.watch_cover_turn_deg.is_finite()
                && r.watch_cover_turn_deg > 0.0
                && r.watch_cover_turn_deg < 180.0,
            "rule_one.watch_cover_turn_deg",
            r.watch_cover_turn_deg,
            "must be in (0, 180)",
        )?;
        positive("rule_one.watch_horizon_s", r.watch_horizon_s)?;
        check(
            r.watch_belief_particles as usize <= crate::rules::MAX_BELIEF_PARTICLES,
            "rule_one.watch_belief_particles",
            r.watch_belief_particles,
            "must be at most 256",
        )?;
        check(
            r.watch_belief_detect.is_finite() && (0.0..1.0).contains(&r.watch_belief_detect),
            "rule_one.watch_belief_detect",
            r.watch_belief_detect,
            "must be in [0, 1)",
        )?;
        positive("rule_one.watch_belief_turn_s", r.watch_belief_turn_s)?;
        non_negative("rule_one.watch_belief_dwell_mps", r.watch_belief_dwell_mps)?;
        non_negative(
            "rule_one.watch_belief_dwell_pause_s",
            r.watch_belief_dwell_pause_s,
        )?;
        check(
            r.watch_belief_range_near_m.is_finite() && r.watch_belief_range_near_m >= 0.0,
            "rule_one.watch_belief_range_near_m",
            r.watch_belief_range_near_m,
            "must be a distance >= 0 (0: off)",
        )?;
        check(
            r.watch_belief_range_far_m == 0.0
                || (r.watch_belief_range_far_m.is_finite()
                    && r.watch_belief_range_far_m > r.watch_belief_range_near_m),
            "rule_one.watch_belief_range_far_m",
            r.watch_belief_range_far_m,
            "must be 0 (off) or beyond rule_one.watch_belief_range_near_m",
        )?;
        share(
            "rule_one.watch_belief_keep_share",
            r.watch_belief_keep_share,
        )?;
        share(
            "rule_one.watch_belief_carry_share",
            r.watch_belief_carry_share,
        )?;
        non_negative("rule_one.watch_belief_carry_s", r.watch_belief_carry_s)?;

        non_negative("rule_one.watch_rearm_s", r.watch_rearm_s)?;
        positive(
            "rule_one.watch_return_tolerance_m",
            r.watch_return_tolerance_m,
        )?;
        let t = &self.rule_two;
        positive("rule_two.breadcrumb_spacing_m", t.breadcrumb_spacing_m)?;
        positive("rule_two.search_sweep_step_deg", t.search_sweep_step_deg)?;
        non_negative("rule_two.watch_climb_m", t.watch_climb_m)?;
        check(
            t.search_sweep_max_deg.is_finite()
                && t.search_sweep_max_deg >= t.search_sweep_step_deg
                && t.search_sweep_max_deg <= 180.0,
            "rule_two.search_sweep_max_deg",
            t.search_sweep_max_deg,
            "must be in [search_sweep_step_deg, 180]",
        )?;
        share(
            "rule_two.lost_among_look_alikes_share",
            t.lost_among_look_alikes_share,
        )?;
        let e = &self.aem;
        non_negative("aem.theta", e.theta)?;
        check(
            e.confirm_frames >= 1,
            "aem.confirm_frames",
            e.confirm_frames,
            "must be >= 1",
        )?;
        check(
            e.rule_one_max_frames >= 1,
            "aem.rule_one_max_frames",
            e.rule_one_max_frames,
            "must be >= 1",
        )?;
        check(
            e.rule_two_max_frames >= 1,
            "aem.rule_two_max_frames",
            e.rule_two_max_frames,
            "must be >= 1",
        )?;
        check(
            e.give_up_frames >= 1,
            "aem.give_up_frames",
            e.give_up_frames,
            "must be >= 1",
        )?;
        let s = &self.safety;
        non_negative("safety.bounds_margin_m", s.bounds_margin_m)?;
        non_negative("safety.obstacle_margin_m", s.obstacle_margin_m)?;
        non_negative("safety.min_altitude_m", s.min_altitude_m)?;
        let c = &self.cof;
        check(
            c.gamma.is_finite() && (0.0..=1.0).contains(&c.gamma),
            "cof.gamma",
            c.gamma,
            "must be in [0, 1]",
        )?;
        for (name, v) in [
            ("cof.eta_int", c.eta_int),
            ("cof.gamma_int", c.gamma_int),
            ("cof.eta_ocl", c.eta_ocl),
            ("cof.gamma_ocl", c.gamma_ocl),
            ("cof.mu_int", c.mu_int[0]),
            ("cof.mu_int", c.mu_int[1]),
            ("cof.mu_int", c.mu_int[2]),
            ("cof.mu_ocl", c.mu_ocl[0]),
            ("cof.mu_ocl", c.mu_ocl[1]),
            ("cof.mu_ocl", c.mu_ocl[2]),
            ("cof.lambda_int", c.lambda_int[0]),
            ("cof.lambda_int", c.lambda_int[1]),
            ("cof.lambda_ocl", c.lambda_ocl),
            ("cof.recovery_reward", c.recovery_reward),
            ("cof.error_unobserved_m", c.error_unobserved_m),
            ("cof.stability_horizon_s", c.stability_horizon_s),
        ] {
            non_negative(name, v)?;
        }
        positive("cof.error_max_m", c.error_max_m)?;
        Ok(())
    }
}
