//! The `[run]` section of a stage's configuration file: what the supervisor tells every stage
//! about the run it is part of (docs/contract.md, "Stage configuration"). The supervisor
//! writes it (`cel run`, `cel conformance`, `cel replay`); the stage runtime and the stages read
//! it with this one type. A stage ignores the keys it does not use; keys it does not know (a
//! newer supervisor's) are ignored too, so a stage built against this contract keeps working.

use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// The `[run]` section. Every key is optional: a stage started by hand gets none.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RunSection {
    /// The run's id, as in every message header's `run_id` (decimal).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub run_id: Option<String>,
    /// The scenario file (absolute).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scenario: Option<PathBuf>,
    /// Training on several scenarios: episode i runs `scenarios[i % n]` (absolute paths).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scenarios: Option<Vec<PathBuf>>,
    /// `lockstep` or `realtime`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mode: Option<String>,
    /// The seed of the run's first episode.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<i64>,
    /// The pipeline's name (its file's `name`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pipeline: Option<String>,
    /// The pipeline file's directory: stages resolve relative paths in their configuration
    /// (weights, ...) against it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pipeline_dir: Option<PathBuf>,
    /// How the stage waits for its inputs: `block` or `spin:US` (the stage runtime reads it;
    /// docs/benchmarks.md, "Wait strategies").
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wait: Option<String>,
    /// How the data services are carried: `iceoryx2` (the default) or `uds` (the stage runtime
    /// reads it; docs/benchmarks.md, "The whole pipeline over sockets").
    #[serde(skip_serializing_if = "Option::is_none")]
    pub transport: Option<String>,
    /// With `uds`: how long a stage's inputs may take to connect to their publishers' sockets
    /// (and a lost publisher to come back) before the stage gives up, ms (default 10000).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub connect_timeout_ms: Option<u64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_section_reads_back_as_written_and_ignores_keys_it_does_not_know() {
        let run = RunSection {
            run_id: Some("42".into()),
            scenario: Some("/s/test-1.toml".into()),
            scenarios: Some(vec!["/s/a.toml".into(), "/s/b.toml".into()]),
            mode: Some("lockstep".into()),
            seed: Some(7),
            pipeline: Some("CEL(Rules)".into()),
            pipeline_dir: Some("/p".into()),
            wait: Some("spin:1000".into()),
            transport: Some("uds".into()),
            connect_timeout_ms: Some(500),
        };
        let json = serde_json::to_string(&run).expect("serialise");
        assert_eq!(
            serde_json::from_str::<RunSection>(&json).expect("read"),
            run
        );
        let newer: RunSection =
            serde_json::from_str(r#"{"seed": 3, "a_key_from_a_newer_supervisor": true}"#)
                .expect("unknown keys are ignored");
        assert_eq!(newer.seed, Some(3));
        assert_eq!(newer.scenario, None);
    }
}
