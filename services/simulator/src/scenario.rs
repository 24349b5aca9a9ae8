//! Scenario files: the world, the target, the distractors, the UAV and the episode rules.
//! Every parameter is documented in docs/scenarios.md; every number has an allowed range that
//! is checked, so a typo or an impossible value is an error naming file, key and range.

use cel_stage::toml_location::{field_at, line_col};
use serde::{Deserialize, Serialize};
use shared_types::geometry::ActionSteps;
use std::path::{Path, PathBuf};

/// A scenario as read from its TOML file (after `--set` overrides).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    pub name: String,
    pub description: String,
    pub area: Area,
    pub layout: Layout,
    pub uav: Uav,
    pub steps: ActionSteps,
    pub episode: EpisodeRules,
    pub target: Target,
    pub occlusion: Occlusion,
    pub buildings: Buildings,
    pub trees: Trees,
    pub distractors: Distractors,
    pub vehicles: Vehicles,
}

impl Default for Scenario {
    fn default() -> Self {
        Scenario {
            name: "default".into(),
            description: String::new(),
            area: Area::default(),
            layout: Layout::default(),
            uav: Uav::default(),
            steps: ActionSteps::default(),
            episode: EpisodeRules::default(),
            target: Target::default(),
            occlusion: Occlusion::default(),
            buildings: Buildings::default(),
            trees: Trees::default(),
            distractors: Distractors::default(),
            vehicles: Vehicles::default(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Area {
    /// Extent of the flight area along x and y, metres (the boundary).
    pub width_m: f32,
    pub height_m: f32,
}
impl Default for Area {
    fn default() -> Self {
        Area {
            width_m: 100.0,
            height_m: 100.0,
        }
    }
}

/// Ground layout families: the training and first test scenarios share `blocks`; test-4 and
/// test-5 use layouts never seen in training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LayoutKind {
    /// Streets on a grid with grass blocks and a plaza.
    Blocks,
    /// A park: winding paths, lawns, few buildings.
    Park,
    /// A campus: wide plazas, long buildings, tiled squares.
    Campus,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Layout {
    pub kind: LayoutKind,
    /// Roads (or paths) per direction.
    pub roads: u32,
}
impl Default for Layout {
    fn default() -> Self {
        Layout {
            kind: LayoutKind::Blocks,
            roads: 2,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Uav {
    pub altitude_m: f32,
    pub min_altitude_m: f32,
    pub max_altitude_m: f32,
    /// Gimbal pitch below the horizon, degrees.
    pub pitch_deg: f32,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f32,
    pub image_width: u32,
    pub image_height: u32,
    /// The UAV starts this far (range, metres) from the target's start, behind it.
    pub start_distance_m: [f32; 2],
    /// Start heading error from facing the target, degrees (range +-).
    pub start_yaw_error_deg: f32,
    /// Collision radius of the UAV, metres.
    pub radius_m: f32,
}
impl Default for Uav {
    fn default() -> Self {
        Uav {
            altitude_m: 12.0,
            min_altitude_m: 4.0,
            max_altitude_m: 40.0,
            pitch_deg: 50.0,
            hfov_deg: 50.0,
            image_width: 480,
            image_height: 480,
            start_distance_m: [9.0, 13.0],
            start_yaw_error_deg: 15.0,
            radius_m: 0.5,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EpisodeRules {
    /// Step limit (one step = one frame = one action).
    pub max_steps: u32,
    /// Steps the target may be lost before the episode fails.
    pub loss_limit_steps: u32,
    /// Visible fraction above which the target counts as truly visible.
    pub visible_threshold: f32,
    /// "Near the image centre": within this fraction of the image size from the centre.
    pub centre_fraction: f32,
    /// Width of the boundary band where r_b starts to penalise, metres.
    pub boundary_margin_m: f32,
}
impl Default for EpisodeRules {
    fn default() -> Self {
        EpisodeRules {
            max_steps: 2000,
            loss_limit_steps: 600,
            visible_threshold: 0.4,
            centre_fraction: 0.3,
            boundary_margin_m: 3.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Target {
    pub speed_mps: f32,
    /// Route length from start to end, metres.
    pub route_length_m: f32,
    /// Turns along the route.
    pub turns: u32,
    /// Chance of a pause at each waypoint, and its length in steps (range).
    pub pause_probability: f32,
    pub pause_steps: [u32; 2],
    /// Shirt colour (RGB 0..255) and pattern.
    pub shirt: [u8; 3],
    pub pattern: ShirtPattern,
    /// Test Scenario-7: the target opens an umbrella to hide, with this chance per route
    /// segment, for this many steps (range).
    pub umbrella_probability: f32,
    pub umbrella_steps: [u32; 2],
}
impl Default for Target {
    fn default() -> Self {
        Target {
            speed_mps: 1.2,
            route_length_m: 40.0,
            turns: 3,
            pause_probability: 0.3,
            pause_steps: [30, 90],
            shirt: [220, 40, 40],
            pattern: ShirtPattern::Stripes,
            umbrella_probability: 0.0,
            umbrella_steps: [150, 360],
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ShirtPattern {
    Plain,
    Stripes,
    Checks,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Occlusion {
    /// Share of the target's route that runs under or behind occluders (paper Test
    /// Scenario-2: 40-70 %).
    pub ratio: f32,
    /// What occludes the route.
    pub kind: OccluderKind,
    /// Occluded stretches are placed at random along the route (Test Scenario-5) rather than
    /// in one block.
    pub random_placement: bool,
}
impl Default for Occlusion {
    fn default() -> Self {
        Occlusion {
            ratio: 0.0,
            kind: OccluderKind::Mixed,
            random_placement: true,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OccluderKind {
    Trees,
    Buildings,
    Mixed,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Buildings {
    /// Buildings placed off the route (scenery), besides those that occlude it.
    pub count: u32,
    pub height_m: [f32; 2],
    pub size_m: [f32; 2],
}
impl Default for Buildings {
    fn default() -> Self {
        Buildings {
            count: 8,
            height_m: [5.0, 14.0],
            size_m: [6.0, 14.0],
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Trees {
    /// Trees placed off the route (scenery).
    pub count: u32,
    pub canopy_radius_m: [f32; 2],
    pub height_m: [f32; 2],
}
impl Default for Trees {
    fn default() -> Self {
        Trees {
            count: 25,
            canopy_radius_m: [1.8, 3.2],
            height_m: [4.0, 7.0],
        }
    }
}

/// Distractor appearance levels of the paper (Methods, Rule 2): similarity to the target of
/// 55-75 % (normal), 75-90 % (moderate), above 90 % (intense).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InterferenceLevel {
    Normal,
    Moderate,
    Intense,
}

impl InterferenceLevel {
    /// The paper's similarity band of the level.
    pub fn band(self) -> (f32, f32) {
        match self {
            InterferenceLevel::Normal => (0.55, 0.75),
            InterferenceLevel::Moderate => (0.75, 0.90),
            InterferenceLevel::Intense => (0.90, 0.99),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Distractors {
    pub count: u32,
    pub level: InterferenceLevel,
    /// How many of them walk close to the target's route (the rest wander the area).
    pub near_route: u32,
    pub speed_mps: f32,
}
impl Default for Distractors {
    fn default() -> Self {
        Distractors {
            count: 0,
            level: InterferenceLevel::Intense,
            near_route: 0,
            speed_mps: 1.1,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Vehicles {
    pub count: u32,
    pub speed_mps: f32,
}
impl Default for Vehicles {
    fn default() -> Self {
        Vehicles {
            count: 0,
            speed_mps: 5.0,
        }
    }
}

/// A scenario problem, located by file, line and key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{file}{}: {key}: {message}", line.map(|l| format!(":{l}")).unwrap_or_default())]
pub struct ScenarioError {
    pub file: String,
    pub line: Option<usize>,
    pub key: String,
    pub message: String,
}

/// Short names accepted by `--set` besides the dotted keys.
const ALIASES: &[(&str, &str)] = &[
    ("occlusion_ratio", "occlusion.ratio"),
    ("distractors", "distractors.count"),
    ("distractor_level", "distractors.level"),
    ("max_steps", "episode.max_steps"),
    ("altitude", "uav.altitude_m"),
    ("image_width", "uav.image_width"),
    ("image_height", "uav.image_height"),
];

impl Scenario {
    /// Reads, overrides (`key=value` pairs) and checks a scenario file.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Scenario, ScenarioError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError {
            file: file.clone(),
            line: None,
            key: "-".into(),
            message: format!("cannot read scenario: {e}"),
        })?;
        Self::parse(&file, &text, overrides)
    }

    /// Parses scenario text as if it came from `file`.
    pub fn parse(file: &str, text: &str, overrides: &[String]) -> Result<Scenario, ScenarioError> {
        let mut table: toml::Table = text.parse().map_err(|e: toml::de::Error| {
            let offset = e.span().map(|s| s.start);
            ScenarioError {
                file: file.into(),
                line: offset.map(|o| line_col(text, o).0),
                key: offset
                    .and_then(|o| field_at(text, o))
                    .unwrap_or_else(|| "-".into()),
                message: e.message().trim().to_string(),
            }
        })?;
        for o in overrides {
            apply_override(&mut table, o).map_err(|message| ScenarioError {
                file: file.into(),
                line: None,
                key: format!("--set {o}"),
                message,
            })?;
        }
        // Deserialise from the text when there is no override, so unknown keys and type
        // errors come with their line.
        let scenario: Scenario = if overrides.is_empty() {
            toml::from_str(text).map_err(|e| {
                let offset = e.span().map(|s| s.start);
                ScenarioError {
                    file: file.into(),
                    line: offset.map(|o| line_col(text, o).0),
                    key: offset
                        .and_then(|o| field_at(text, o))
                        .unwrap_or_else(|| "-".into()),
                    message: e.message().trim().to_string(),
                }
            })?
        } else {
            toml::Value::Table(table)
                .try_into()
                .map_err(|e: toml::de::Error| ScenarioError {
                    file: file.into(),
                    line: None,
                    key: "-".into(),
                    message: e.message().trim().to_string(),
                })?
        };
        scenario
            .validate()
            .map_err(|(key, message)| ScenarioError {
                file: file.into(),
                line: find_key_line(text, &key),
                key,
                message,
            })?;
        Ok(scenario)
    }

    /// Range checks of every number; returns the offending key and why.
    pub fn validate(&self) -> Result<(), (String, String)> {
        fn check(key: &str, v: f32, lo: f32, hi: f32) -> Result<(), (String, String)> {
            if !v.is_finite() || v < lo || v > hi {
                return Err((
                    key.into(),
                    format!("{v} is out of range (allowed {lo} to {hi})"),
                ));
            }
            Ok(())
        }
        fn check_u(key: &str, v: u32, lo: u32, hi: u32) -> Result<(), (String, String)> {
            if v < lo || v > hi {
                return Err((
                    key.into(),
                    format!("{v} is out of range (allowed {lo} to {hi})"),
                ));
            }
            Ok(())
        }
        fn check_range(key: &str, r: [f32; 2], lo: f32, hi: f32) -> Result<(), (String, String)> {
            check(key, r[0], lo, hi)?;
            check(key, r[1], lo, hi)?;
            if r[0] > r[1] {
                return Err((
                    key.into(),
                    format!(
                        "[{}, {}]: the first value must not exceed the second",
                        r[0], r[1]
                    ),
                ));
            }
            Ok(())
        }
        check("area.width_m", self.area.width_m, 30.0, 1000.0)?;
        check("area.height_m", self.area.height_m, 30.0, 1000.0)?;
        check_u("layout.roads", self.layout.roads, 0, 8)?;
        let u = &self.uav;
        check("uav.min_altitude_m", u.min_altitude_m, 2.0, 100.0)?;
        check(
            "uav.max_altitude_m",
            u.max_altitude_m,
            u.min_altitude_m,
            200.0,
        )?;
        check(
            "uav.altitude_m",
            u.altitude_m,
            u.min_altitude_m,
            u.max_altitude_m,
        )?;
        check("uav.pitch_deg", u.pitch_deg, 20.0, 90.0)?;
        check("uav.hfov_deg", u.hfov_deg, 10.0, 120.0)?;
        check_u(
            "uav.image_width",
            u.image_width,
            60,
            shared_types::MAX_FRAME_WIDTH as u32,
        )?;
        check_u(
            "uav.image_height",
            u.image_height,
            60,
            shared_types::MAX_FRAME_HEIGHT as u32,
        )?;
        check_range("uav.start_distance_m", u.start_distance_m, 0.0, 100.0)?;
        check("uav.start_yaw_error_deg", u.start_yaw_error_deg, 0.0, 180.0)?;
        check("uav.radius_m", u.radius_m, 0.05, 5.0)?;
        check("steps.horizontal_m", self.steps.horizontal_m, 0.01, 5.0)?;
        check("steps.vertical_m", self.steps.vertical_m, 0.01, 5.0)?;
        check("steps.yaw_deg", self.steps.yaw_deg, 0.1, 45.0)?;
        let e = &self.episode;
        check_u("episode.max_steps", e.max_steps, 10, 1_000_000)?;
        check_u("episode.loss_limit_steps", e.loss_limit_steps, 1, 1_000_000)?;
        check("episode.visible_threshold", e.visible_threshold, 0.0, 1.0)?;
        check("episode.centre_fraction", e.centre_fraction, 0.05, 0.5)?;
        check("episode.boundary_margin_m", e.boundary_margin_m, 0.0, 50.0)?;
        let t = &self.target;
        check("target.speed_mps", t.speed_mps, 0.1, 5.0)?;
        check("target.route_length_m", t.route_length_m, 5.0, 2000.0)?;
        check_u("target.turns", t.turns, 0, 20)?;
        check("target.pause_probability", t.pause_probability, 0.0, 1.0)?;
        if t.pause_steps[0] > t.pause_steps[1] {
            return Err((
                "target.pause_steps".into(),
                "the first value must not exceed the second".into(),
            ));
        }
        check(
            "target.umbrella_probability",
            t.umbrella_probability,
            0.0,
            1.0,
        )?;
        if t.umbrella_steps[0] > t.umbrella_steps[1] {
            return Err((
                "target.umbrella_steps".into(),
                "the first value must not exceed the second".into(),
            ));
        }
        check("occlusion.ratio", self.occlusion.ratio, 0.0, 0.9)?;
        check_u("buildings.count", self.buildings.count, 0, 200)?;
        check_range("buildings.height_m", self.buildings.height_m, 1.0, 100.0)?;
        check_range("buildings.size_m", self.buildings.size_m, 1.0, 100.0)?;
        check_u("trees.count", self.trees.count, 0, 500)?;
        check_range(
            "trees.canopy_radius_m",
            self.trees.canopy_radius_m,
            0.3,
            10.0,
        )?;
        check_range("trees.height_m", self.trees.height_m, 1.0, 40.0)?;
        check_u("distractors.count", self.distractors.count, 0, 40)?;
        check_u(
            "distractors.near_route",
            self.distractors.near_route,
            0,
            self.distractors.count,
        )?;
        check(
            "distractors.speed_mps",
            self.distractors.speed_mps,
            0.0,
            5.0,
        )?;
        check_u("vehicles.count", self.vehicles.count, 0, 40)?;
        check("vehicles.speed_mps", self.vehicles.speed_mps, 0.0, 30.0)?;
        Ok(())
    }
}

/// Sets `key=value` (dotted key or alias) in a scenario table; the value is parsed as TOML.
fn apply_override(table: &mut toml::Table, spec: &str) -> Result<(), String> {
    let (key, value) = spec
        .split_once('=')
        .ok_or_else(|| "expected KEY=VALUE".to_string())?;
    let key = key.trim();
    let key = ALIASES
        .iter()
        .find(|(a, _)| *a == key)
        .map(|(_, k)| *k)
        .unwrap_or(key);
    let value: toml::Value = format!("v = {}", value.trim())
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.trim().to_string()));
    let parts: Vec<&str> = key.split('.').collect();
    let mut cur = table;
    for part in &parts[..parts.len() - 1] {
        cur = cur
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| format!("'{part}' is not a table"))?;
    }
    let last = parts[parts.len() - 1];
    cur.insert(last.to_string(), value);
    Ok(())
}

/// Line of `section.key` in the scenario text, if written there.
fn find_key_line(text: &str, dotted: &str) -> Option<usize> {
    let (section, key) = match dotted.rsplit_once('.') {
        Some((s, k)) => (Some(s), k),
        None => (None, dotted),
    };
    let mut current: Option<String> = None;
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.starts_with('[') {
            current = Some(l.trim_matches(|c| c == '[' || c == ']').trim().to_string());
            continue;
        }
        let k = l.split('=').next().map(str::trim).unwrap_or("");
        if k == key && current.as_deref() == section {
            return Some(i + 1);
        }
    }
    None
}

/// The scenario files shipped with the project, relative to the workspace root.
pub fn shipped_scenarios() -> Vec<PathBuf> {
    [
        "training-1",
        "training-2",
        "training-3",
        "training-4",
        "test-1",
        "test-2",
        "test-3",
        "test-4",
        "test-5",
    ]
    .iter()
    .map(|n| PathBuf::from(format!("scenarios/{n}.toml")))
    .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_empty_file_gives_the_documented_defaults() {
        let s = Scenario::parse("s.toml", "", &[]).unwrap();
        assert_eq!(s, Scenario::default());
    }

    #[test]
    fn an_out_of_range_value_names_file_line_key_and_range() {
        let e =
            Scenario::parse("s.toml", "name = \"x\"\n[occlusion]\nratio = 1.5\n", &[]).unwrap_err();
        assert_eq!(e.line, Some(3));
        assert_eq!(e.key, "occlusion.ratio");
        assert!(
            e.to_string()
                .starts_with("s.toml:3: occlusion.ratio: 1.5 is out of range (allowed 0 to 0.9)"),
            "{e}"
        );
    }

    #[test]
    fn a_negative_count_is_refused() {
        let e = Scenario::parse("s.toml", "[distractors]\ncount = -3\n", &[]).unwrap_err();
        assert_eq!(e.line, Some(2), "{e}");
        assert!(e.key.starts_with("distractors"), "{e}");
    }

    #[test]
    fn an_unknown_key_is_refused_with_its_line() {
        let e = Scenario::parse("s.toml", "[target]\nspeed = 2.0\n", &[]).unwrap_err();
        assert_eq!(e.line, Some(2));
        assert_eq!(e.key, "target.speed");
        assert!(e.message.contains("unknown field"), "{e}");
    }

    #[test]
    fn overrides_take_dotted_keys_and_aliases_and_are_checked() {
        let s = Scenario::parse(
            "s.toml",
            "",
            &["occlusion_ratio=0.6".into(), "distractors.count=4".into()],
        )
        .unwrap();
        assert_eq!(s.occlusion.ratio, 0.6);
        assert_eq!(s.distractors.count, 4);
        let e = Scenario::parse("s.toml", "", &["occlusion_ratio=1.5".into()]).unwrap_err();
        assert!(
            e.to_string()
                .contains("occlusion.ratio: 1.5 is out of range"),
            "{e}"
        );
        let e = Scenario::parse("s.toml", "", &["target.sped=1".into()]).unwrap_err();
        assert!(e.to_string().contains("unknown field"), "{e}");
    }
}
