//! Pipeline files: which command runs each stage, with its arguments, environment, restart
//! policy and configuration.
//!
//! ```toml
//! name = "CEL(Rules)"
//! [stages.perception]
//! command = "cel-perception"      # bare name: next to `cel`, then $PATH; with a '/': relative
//! args = ["--threads", "1"]       # to this file
//! env = { MY_VAR = "1" }
//! restart = "on-failure"          # never | on-failure | always
//! max_restarts = 3                # at most this many restarts within
//! restart_window_s = 60           # any window of this many seconds (then the run fails)
//! heartbeat_timeout_ms = 3000
//! input_deadline_ms = 1000        # hung: an input held this long without an output
//! wait = "block"                  # or "spin:US": poll the inputs around their expected
//!                                 # arrival (docs/benchmarks.md, "Wait strategies")
//! [stages.perception.config]      # written to the stage's --config file
//! threshold = 0.6
//! ```
//!
//! A file may extend another (`extends = "cel-rules.toml"`, relative to the extending file):
//! it is read as the other file with its own keys laid over, table by table (a key it sets
//! replaces the base's, a table it sets is merged into the base's), so a variant of an agent
//! says only what it changes. Relative paths (commands with a '/', a policy's `weights`) are
//! resolved against the file `cel` was given, not the base's, so keep a base and its
//! variants in one directory (docs/architecture.md, "Pipeline files").

use cel_stage::toml_location::{field_at, line_col};
use cel_stage::wait::{WaitStrategy, WaitStrategyError};
use serde::Deserialize;
use shared_types::StageId;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// When a stage that ended is started again.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    Never,
    #[default]
    OnFailure,
    Always,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PipelineFile {
    /// The pipeline file this one is laid over (relative to this file).
    extends: Option<toml::Spanned<String>>,
    name: Option<String>,
    description: Option<String>,
    #[serde(default)]
    stages: BTreeMap<toml::Spanned<String>, toml::Spanned<StageFile>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct StageFile {
    command: Option<String>,
    #[serde(default)]
    args: Vec<String>,
    #[serde(default)]
    env: BTreeMap<String, String>,
    #[serde(default)]
    restart: RestartPolicy,
    #[serde(default = "default_max_restarts")]
    max_restarts: u32,
    #[serde(default = "default_restart_window_s")]
    restart_window_s: f64,
    #[serde(default = "default_heartbeat_timeout_ms")]
    heartbeat_timeout_ms: u64,
    #[serde(default = "default_input_deadline_ms")]
    input_deadline_ms: u64,
    wait: Option<toml::Spanned<String>>,
    cpus: Option<toml::Spanned<String>>,
    #[serde(default)]
    config: toml::Table,
}

/// Restarts count within a sliding window of this many seconds (dora-rs style): a long run
/// survives isolated faults, a stage that keeps dying fails the run.
fn default_restart_window_s() -> f64 {
    60.0
}

fn default_max_restarts() -> u32 {
    3
}
fn default_heartbeat_timeout_ms() -> u64 {
    3000
}
/// Far above any stage's compute time on a loaded machine (perception, the slowest, takes a
/// few ms a frame), far below the heartbeat timeout.
fn default_input_deadline_ms() -> u64 {
    1000
}

/// One stage of a loaded pipeline, its command resolved.
#[derive(Debug, Clone)]
pub struct StageSpec {
    pub role: StageId,
    /// The command as written in the file.
    pub command_text: String,
    /// The executable that runs.
    pub program: PathBuf,
    pub args: Vec<String>,
    pub env: BTreeMap<String, String>,
    pub restart: RestartPolicy,
    pub max_restarts: u32,
    /// `max_restarts` counts the restarts within any window of this length.
    pub restart_window: std::time::Duration,
    pub heartbeat_timeout_ms: u64,
    /// A stage that holds an input this long without publishing its output is hung (the
    /// supervisor observes every service; docs/faults.md).
    pub input_deadline_ms: u64,
    /// How the stage waits for its inputs (written to its `[run] wait`).
    pub wait: WaitStrategy,
    /// The CPUs the stage's process may run on (`cpus = "1"`, `"0,2-3"`; `sched_setaffinity`
    /// between fork and exec); `None`: wherever the supervisor may (docs/benchmarks.md,
    /// "Stages pinned to cores").
    pub cpus: Option<Vec<usize>>,
    pub config: toml::Table,
}

/// A loaded, checked pipeline.
#[derive(Debug, Clone)]
pub struct Pipeline {
    pub path: PathBuf,
    pub name: String,
    pub description: String,
    /// In data-flow order: simulator, perception, memory, cognition, policy.
    pub stages: Vec<StageSpec>,
}

/// A problem with a pipeline file, located by line, column and field.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{}{}: {}{message}", path.display(), location(*line, *column), field.as_deref().map(|f| format!("{f}: ")).unwrap_or_default())]
pub struct PipelineError {
    pub path: PathBuf,
    pub line: Option<usize>,
    pub column: Option<usize>,
    pub field: Option<String>,
    pub message: String,
}

fn location(line: Option<usize>, column: Option<usize>) -> String {
    match (line, column) {
        (Some(l), Some(c)) => format!(":{l}:{c}"),
        (Some(l), None) => format!(":{l}"),
        _ => String::new(),
    }
}

impl Pipeline {
    /// Every stage waits for its inputs this way (`--wait`), whatever the file says.
    pub fn set_wait(&mut self, wait: WaitStrategy) {
        for s in &mut self.stages {
            s.wait = wait;
        }
    }

    /// Reads, parses and checks `path`; resolves every command. Nothing is spawned.
    pub fn load(path: &Path) -> Result<Pipeline, PipelineError> {
        let text = std::fs::read_to_string(path).map_err(|e| PipelineError {
            path: path.to_path_buf(),
            line: None,
            column: None,
            field: None,
            message: format!("cannot read pipeline file: {e}"),
        })?;
        Self::parse(path, &text)
    }

    /// Parses pipeline text as if it were the file `path` (and reads the files it extends).
    pub fn parse(path: &Path, text: &str) -> Result<Pipeline, PipelineError> {
        let src = Source {
            path,
            text,
            located: true,
        };
        let file = src.typed()?;
        if file.extends.is_none() {
            return src.build(&file);
        }
        // Laid over the files it extends: checked as one file, errors without a line.
        let table = pipeline_table(&src, &file, &mut Vec::new())?;
        let merged = toml::to_string(&table).map_err(|e| src.error(None, None, e.to_string()))?;
        let src = Source {
            path,
            text: &merged,
            located: false,
        };
        let file = src.typed()?;
        src.build(&file)
    }

    /// Adds a scenario override (`KEY=VALUE`, as `--set`) to the simulator's
    /// `[stages.simulator.config] set` list, after those the pipeline file has.
    pub fn add_scenario_override(&mut self, kv: &str) {
        if let Some(sim) = self
            .stages
            .iter_mut()
            .find(|s| s.role == StageId::Simulator)
        {
            let set = sim
                .config
                .entry("set")
                .or_insert_with(|| toml::Value::Array(Vec::new()));
            if let toml::Value::Array(list) = set {
                list.push(toml::Value::String(kv.to_string()));
            } else {
                *set = toml::Value::Array(vec![toml::Value::String(kv.to_string())]);
            }
        }
    }

    /// Replaces the command of one stage (`--stage NAME=COMMAND [ARGS...]`).
    pub fn override_stage(&mut self, spec: &str) -> Result<(), String> {
        let (name, command) = spec
            .split_once('=')
            .ok_or_else(|| format!("--stage '{spec}': expected NAME=COMMAND"))?;
        let role = StageId::from_name(name.trim())
            .filter(|r| *r != StageId::Supervisor)
            .ok_or_else(|| format!("--stage '{spec}': unknown stage '{name}'"))?;
        let mut words = command.split_whitespace();
        let program_text = words
            .next()
            .ok_or_else(|| format!("--stage '{spec}': missing command"))?;
        let program = resolve_command(program_text, Path::new("."))
            .ok_or_else(|| format!("--stage '{spec}': command '{program_text}' not found"))?;
        let stage = self
            .stages
            .iter_mut()
            .find(|s| s.role == role)
            .ok_or_else(|| format!("--stage '{spec}': the pipeline has no stage '{name}'"))?;
        stage.command_text = command.to_string();
        stage.program = program;
        stage.args = words.map(str::to_string).collect();
        Ok(())
    }
}

/// How many files a chain of `extends` may hold.
const MAX_EXTENDS: usize = 8;

/// The pipeline file of `src` (`file`: its text, already checked as a pipeline file) as a
/// table, with the files it extends laid under it (`chain`: the files that extend it, to
/// refuse a cycle). Every base is checked on its own text first, so its errors name its own
/// line.
fn pipeline_table(
    src: &Source,
    file: &PipelineFile,
    chain: &mut Vec<PathBuf>,
) -> Result<toml::Table, PipelineError> {
    let path = src.path;
    let mut own: toml::Table = toml::from_str(src.text).map_err(|e| {
        src.error(
            e.span().map(|s| s.start),
            None,
            e.message().trim().to_string(),
        )
    })?;
    own.remove("extends");
    let Some(base) = &file.extends else {
        return Ok(own);
    };
    let at = Some(base.span().start);
    let field = Some("extends".to_string());
    let dir = path.parent().unwrap_or(Path::new("."));
    let base_path = dir.join(base.get_ref());
    let canonical = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    chain.push(canonical(path));
    if chain.contains(&canonical(&base_path)) {
        return Err(src.error(
            at,
            field,
            format!(
                "{} is already in the chain of files that extend this one: a cycle",
                base_path.display()
            ),
        ));
    }
    if chain.len() >= MAX_EXTENDS {
        return Err(src.error(
            at,
            field,
            format!("more than {MAX_EXTENDS} files extend one another"),
        ));
    }
    let base_text = std::fs::read_to_string(&base_path).map_err(|e| {
        src.error(
            at,
            field.clone(),
            format!("cannot read {}: {e}", base_path.display()),
        )
    })?;
    let base_src = Source {
        path: &base_path,
        text: &base_text,
        located: true,
    };
    let base_file = base_src.typed()?;
    let mut table = pipeline_table(&base_src, &base_file, chain)?;
    lay_over(&mut table, own);
    Ok(table)
}

/// `over`'s keys laid over `base`: a table merged into the base's table of that name, any
/// other value replacing the base's.
fn lay_over(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => lay_over(b, o),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

/// Pipeline text and the file it is read as, for errors that name a line and a field.
struct Source<'a> {
    path: &'a Path,
    text: &'a str,
    /// The text is the file's own: errors name its line (not so for a pipeline laid over the
    /// files it extends, whose text no file holds).
    located: bool,
}

impl Source<'_> {
    /// The text as a pipeline file, its errors located.
    fn typed(&self) -> Result<PipelineFile, PipelineError> {
        toml::from_str(self.text).map_err(|e| {
            let offset = e.span().map(|s| s.start);
            let field = offset.and_then(|o| field_at(self.text, o));
            self.error(offset, field, e.message().trim().to_string())
        })
    }

    /// The checked pipeline of `file` (parsed from this source).
    fn build(&self, file: &PipelineFile) -> Result<Pipeline, PipelineError> {
        let src = self;
        let path = self.path;
        let base_dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        let mut stages = Vec::new();
        for (name, stage) in &file.stages {
            stages.push(src.stage(name, stage, &base_dir)?);
        }
        for role in StageId::PIPELINE {
            if !stages.iter().any(|s| s.role == role) {
                return Err(src.error(
                    None,
                    Some(format!("stages.{}", role.name())),
                    format!(
                        "missing stage: the pipeline needs a [stages.{}] table",
                        role.name()
                    ),
                ));
            }
        }
        stages.sort_by_key(|s| s.role);
        let name = file.name.clone().unwrap_or_else(|| {
            path.file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "pipeline".into())
        });
        Ok(Pipeline {
            path: path.to_path_buf(),
            name,
            description: file.description.clone().unwrap_or_default(),
            stages,
        })
    }

    fn error(
        &self,
        offset: Option<usize>,
        field: Option<String>,
        message: String,
    ) -> PipelineError {
        let (line, column) = match offset.filter(|_| self.located) {
            Some(o) => {
                let (l, c) = line_col(self.text, o);
                (Some(l), Some(c))
            }
            None => (None, None),
        };
        PipelineError {
            path: self.path.to_path_buf(),
            line,
            column,
            field,
            message,
        }
    }

    /// The `[stages.NAME]` table: its role, program (resolved against `base_dir`), restart
    /// rules, wait strategy and configuration.
    fn stage(
        &self,
        name: &toml::Spanned<String>,
        stage: &toml::Spanned<StageFile>,
        base_dir: &Path,
    ) -> Result<StageSpec, PipelineError> {
        let role = StageId::from_name(name.get_ref())
            .filter(|r| *r != StageId::Supervisor)
            .ok_or_else(|| {
                self.error(
                    Some(name.span().start),
                    Some(format!("stages.{}", name.get_ref())),
                    format!(
                        "unknown stage '{}'; the stages are simulator, perception, memory, cognition, policy",
                        name.get_ref()
                    ),
                )
            })?;
        let spec = stage.get_ref();
        let (command, program) = self.command(name, stage, base_dir)?;
        let wait = match &spec.wait {
            None => WaitStrategy::Block,
            Some(w) => w.get_ref().parse().map_err(|e: WaitStrategyError| {
                self.error(
                    Some(w.span().start),
                    Some(format!("stages.{}.wait", name.get_ref())),
                    e.to_string(),
                )
            })?,
        };
        let cpus = match &spec.cpus {
            None => None,
            Some(list) => Some(
                crate::bench::parse_cpu_list(list.get_ref())
                    .and_then(|cpus| {
                        crate::bench::check_cpus_exist(&cpus, list.get_ref()).map(|()| cpus)
                    })
                    .map_err(|e| {
                        self.error(
                            Some(list.span().start),
                            Some(format!("stages.{}.cpus", name.get_ref())),
                            e.to_string().replacen("--cpus ", "", 1),
                        )
                    })?,
            ),
        };
        Ok(StageSpec {
            role,
            command_text: command.to_string(),
            program,
            args: spec.args.clone(),
            env: spec.env.clone(),
            restart: spec.restart,
            max_restarts: spec.max_restarts,
            restart_window: std::time::Duration::from_secs_f64(
                if spec.restart_window_s.is_finite() {
                    spec.restart_window_s.clamp(0.1, 1e7)
                } else {
                    1e7
                },
            ),
            heartbeat_timeout_ms: spec.heartbeat_timeout_ms.max(100),
            input_deadline_ms: spec.input_deadline_ms.max(50),
            wait,
            cpus,
            config: spec.config.clone(),
        })
    }

    /// A stage's command as written, and the program it names.
    fn command<'s>(
        &self,
        name: &toml::Spanned<String>,
        stage: &'s toml::Spanned<StageFile>,
        base_dir: &Path,
    ) -> Result<(&'s str, PathBuf), PipelineError> {
        let field = format!("stages.{}.command", name.get_ref());
        let command = stage
            .get_ref()
            .command
            .as_deref()
            .map(str::trim)
            .unwrap_or("");
        if command.is_empty() {
            return Err(self.error(
                Some(stage.span().start),
                Some(field),
                "missing command: say which program runs this stage".into(),
            ));
        }
        let program = resolve_command(command, base_dir).ok_or_else(|| {
            self.error(
                Some(stage.span().start),
                Some(field.clone()),
                format!(
                    "command '{command}' not found (looked {})",
                    if command.contains('/') {
                        format!("relative to {}", base_dir.display())
                    } else {
                        "next to the cel binary and on $PATH".into()
                    }
                ),
            )
        })?;
        Ok((command, program))
    }
}

/// Finds the executable for `command`: a path with '/' relative to `base_dir` (or absolute); a
/// bare name next to the running `cel` binary, then on `$PATH`.
pub fn resolve_command(command: &str, base_dir: &Path) -> Option<PathBuf> {
    let is_file = |p: &Path| p.is_file();
    if command.contains('/') {
        let p = Path::new(command);
        let p = if p.is_absolute() {
            p.to_path_buf()
        } else {
            base_dir.join(p)
        };
        return is_file(&p).then_some(p);
    }
    if let Some(dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        let p = dir.join(command);
        if is_file(&p) {
            return Some(p);
        }
        // Test binaries run from target/<profile>/deps; the stage binaries sit one level up.
        if let Some(up) = dir.parent() {
            let p = up.join(command);
            if dir.ends_with("deps") && is_file(&p) {
                return Some(p);
            }
        }
    }
    std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|d| d.join(command))
            .find(|p| is_file(p))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Pipeline, PipelineError> {
        Pipeline::parse(Path::new("p.toml"), text)
    }

    const SH: &str = "/bin/sh";

    fn full() -> String {
        StageId::PIPELINE
            .iter()
            .map(|r| format!("[stages.{}]\ncommand = \"{SH}\"\n", r.name()))
            .collect()
    }

    #[test]
    fn a_complete_pipeline_loads_in_data_flow_order() {
        let p = parse(&full()).expect("loads");
        let roles: Vec<_> = p.stages.iter().map(|s| s.role).collect();
        assert_eq!(roles, StageId::PIPELINE.to_vec());
        assert_eq!(p.stages[0].restart, RestartPolicy::OnFailure);
    }

    #[test]
    fn a_syntax_error_names_line_and_column() {
        let text = format!("{}\n[stages.policy\n", full());
        let e = parse(&text).unwrap_err();
        assert_eq!(e.line, Some(12), "{e}");
        assert!(e.to_string().starts_with("p.toml:12:"), "{e}");
    }

    #[test]
    fn an_unknown_key_names_its_field_and_line() {
        let text = full().replace("[stages.memory]\ncommand", "[stages.memory]\ncomand");
        let e = parse(&text).unwrap_err();
        assert_eq!(e.line, Some(6), "{e}");
        assert_eq!(e.field.as_deref(), Some("stages.memory.comand"), "{e}");
        assert!(e.message.contains("unknown field"), "{e}");
    }

    #[test]
    fn an_unknown_stage_is_refused_with_its_line() {
        let text = format!("{}[stages.planner]\ncommand = \"{SH}\"\n", full());
        let e = parse(&text).unwrap_err();
        assert_eq!(e.line, Some(11), "{e}");
        assert!(e.message.contains("unknown stage 'planner'"), "{e}");
    }

    #[test]
    fn a_missing_command_is_refused() {
        let text = full().replace(
            &format!("[stages.cognition]\ncommand = \"{SH}\"\n"),
            "[stages.cognition]\nargs = []\n",
        );
        let e = parse(&text).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("stages.cognition.command"), "{e}");
        assert!(e.message.contains("missing command"), "{e}");
        assert_eq!(e.line, Some(7), "{e}");
    }

    #[test]
    fn a_command_that_does_not_exist_is_refused() {
        let text = full().replace(
            &format!("[stages.policy]\ncommand = \"{SH}\""),
            "[stages.policy]\ncommand = \"no-such-program-cel\"",
        );
        let e = parse(&text).unwrap_err();
        assert!(e.message.contains("not found"), "{e}");
    }

    #[test]
    fn a_missing_stage_is_refused() {
        let text = full().replace(&format!("[stages.memory]\ncommand = \"{SH}\"\n"), "");
        let e = parse(&text).unwrap_err();
        assert!(e.message.contains("missing stage"), "{e}");
    }

    #[test]
    fn a_stages_wait_strategy_is_read_and_a_bad_one_names_its_line_and_field() {
        let p = parse(&full().replace(
            "[stages.memory]\n",
            "[stages.memory]\nwait = \"spin:250\"\n",
        ))
        .expect("loads");
        let waits: Vec<_> = p.stages.iter().map(|s| s.wait.to_string()).collect();
        assert_eq!(waits, ["block", "block", "spin:250", "block", "block"]);
        let text = full().replace("[stages.memory]\n", "[stages.memory]\nwait = \"poll\"\n");
        let e = parse(&text).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("stages.memory.wait"), "{e}");
        assert_eq!(e.line, Some(6), "{e}");
        assert!(e.to_string().contains("spin:US"), "{e}");
    }

    #[test]
    fn a_stages_cpus_are_read_and_a_bad_or_missing_cpu_names_its_line_and_field() {
        let p = parse(&full().replace("[stages.memory]\n", "[stages.memory]\ncpus = \"0\"\n"))
            .expect("loads");
        let cpus: Vec<_> = p.stages.iter().map(|s| s.cpus.clone()).collect();
        assert_eq!(cpus, [None, None, Some(vec![0]), None, None]);
        for (list, says) in [
            ("one", "expected CPU numbers"),
            ("4096", "this machine has CPUs 0 to"),
        ] {
            let text = full().replace(
                "[stages.memory]\n",
                &format!("[stages.memory]\ncpus = \"{list}\"\n"),
            );
            let e = parse(&text).unwrap_err();
            assert_eq!(e.field.as_deref(), Some("stages.memory.cpus"), "{e}");
            assert_eq!(e.line, Some(6), "{e}");
            assert!(e.message.contains(says), "{e}");
        }
    }

    #[test]
    fn a_wrong_type_names_the_field() {
        let text = full().replace(
            "[stages.policy]\n",
            "[stages.policy]\nmax_restarts = \"three\"\n",
        );
        let e = parse(&text).unwrap_err();
        assert_eq!(
            e.field.as_deref(),
            Some("stages.policy.max_restarts"),
            "{e}"
        );
    }

    /// A fresh directory for pipeline files, removed when dropped.
    struct Dir(PathBuf);

    impl Dir {
        fn new(tag: &str) -> Dir {
            let d = std::env::temp_dir().join(format!("cel-pipeline-{tag}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&d);
            std::fs::create_dir_all(&d).expect("temp dir");
            Dir(d)
        }

        fn write(&self, name: &str, text: &str) -> PathBuf {
            let p = self.0.join(name);
            std::fs::write(&p, text).expect("write");
            p
        }
    }

    impl Drop for Dir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    #[test]
    fn a_file_that_extends_another_changes_only_what_it_says() {
        let dir = Dir::new("extends");
        let base = format!(
            "name = \"base\"\ndescription = \"the base\"\n{}[stages.cognition.config]\nrules = \"both\"\n[stages.cognition.config.aem]\ntheta = 0.5\ngive_up_frames = 900\n",
            full()
        );
        dir.write("base.toml", &base);
        let variant = dir.write(
            "variant.toml",
            "extends = \"base.toml\"\nname = \"variant\"\n[stages.cognition.config.aem]\ngive_up_frames = 600\n[stages.memory]\nargs = [\"-v\"]\n",
        );
        let p = Pipeline::load(&variant).expect("loads");
        assert_eq!(p.name, "variant");
        assert_eq!(p.description, "the base");
        assert_eq!(p.path, variant);
        let roles: Vec<_> = p.stages.iter().map(|s| s.role).collect();
        assert_eq!(roles, StageId::PIPELINE.to_vec());
        let memory = &p.stages[2];
        assert_eq!(
            (memory.command_text.as_str(), memory.args.clone()),
            (SH, vec!["-v".to_string()])
        );
        let cognition = &p.stages[3].config;
        assert_eq!(cognition["rules"].as_str(), Some("both"));
        let aem = cognition["aem"].as_table().expect("aem table");
        assert_eq!(aem["give_up_frames"].as_integer(), Some(600));
        assert_eq!(aem["theta"].as_float(), Some(0.5));
    }

    #[test]
    fn a_chain_of_extends_that_comes_back_to_itself_is_refused_with_the_line() {
        let dir = Dir::new("cycle");
        dir.write("a.toml", "extends = \"b.toml\"\n");
        let b = dir.write("b.toml", "name = \"b\"\nextends = \"a.toml\"\n");
        let e = Pipeline::load(&b).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("extends"), "{e}");
        assert!(e.message.contains("a cycle"), "{e}");
        assert!(e.path.ends_with("a.toml"), "{e}");
        assert_eq!(e.line, Some(1), "{e}");
    }

    #[test]
    fn a_base_that_cannot_be_read_or_is_wrong_is_named_with_its_line() {
        let dir = Dir::new("missing");
        let v = dir.write("v.toml", "name = \"v\"\nextends = \"nowhere.toml\"\n");
        let e = Pipeline::load(&v).unwrap_err();
        assert_eq!(
            (e.field.as_deref(), e.line),
            (Some("extends"), Some(2)),
            "{e}"
        );
        assert!(e.message.contains("nowhere.toml"), "{e}");
        dir.write(
            "bad.toml",
            &full().replace("[stages.memory]\ncommand", "[stages.memory]\ncomand"),
        );
        let v = dir.write("v.toml", "extends = \"bad.toml\"\n");
        let e = Pipeline::load(&v).unwrap_err();
        assert!(e.path.ends_with("bad.toml"), "{e}");
        assert_eq!(e.field.as_deref(), Some("stages.memory.comand"), "{e}");
        assert_eq!(e.line, Some(6), "{e}");
        // What only the merged pipeline gets wrong is named by its field, without a line.
        dir.write("partial.toml", "[stages.memory]\ncommand = \"/bin/sh\"\n");
        let v = dir.write("v.toml", "extends = \"partial.toml\"\n");
        let e = Pipeline::load(&v).unwrap_err();
        assert!(e.path.ends_with("v.toml"), "{e}");
        assert_eq!(e.line, None, "{e}");
        assert!(e.message.contains("missing stage"), "{e}");
    }
}
