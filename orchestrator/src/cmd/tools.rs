//! The small commands: `cel contract`, `cel status`, `cel clean`, `cel sim render` and
//! `cel check`.

use super::{bad_input, code, parse_domain};
use crate::pipeline::Pipeline;
use crate::{cleanup, status};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// `cel contract`: the message contract as markdown, or JSON.
pub fn contract(json: bool) -> ExitCode {
    if json {
        let v = serde_json::json!({
            "services": shared_types::contract::services(),
            "types": shared_types::contract::types(),
        });
        println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
    } else {
        print!("{}", shared_types::contract::markdown());
    }
    ExitCode::SUCCESS
}

/// `cel status --domain D`.
pub fn status(domain: &str, json: bool) -> ExitCode {
    let domain = match parse_domain(domain) {
        Ok(d) => d,
        Err(code) => return code,
    };
    let (nodes, services) = match status::collect(&domain) {
        Ok(v) => v,
        Err(e) => {
            eprintln!("cel: {e}");
            return ExitCode::from(code::RUN_FAILED);
        }
    };
    if json {
        let v =
            serde_json::json!({ "domain": domain.as_str(), "nodes": nodes, "services": services });
        println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
        return ExitCode::from(code::OK);
    }
    if nodes.is_empty() && services.is_empty() {
        println!("domain '{domain}': no stages and no services");
        return ExitCode::from(code::OK);
    }
    println!(
        "domain '{domain}': {} nodes, {} services",
        nodes.len(),
        services.len()
    );
    print_status_tables(&nodes, &services);
    ExitCode::from(code::OK)
}

fn print_status_tables(nodes: &[status::NodeRow], services: &[status::ServiceRow]) {
    println!("  {:<16} {:>8}  {:<6}  executable", "node", "pid", "state");
    for n in nodes {
        println!(
            "  {:<16} {:>8}  {:<6}  {}",
            n.name,
            n.pid.map(|p| p.to_string()).unwrap_or_else(|| "?".into()),
            n.state,
            n.executable
        );
    }
    println!(
        "  {:<28} {:<18} {:<24} {:>8} {:>6}",
        "service", "pattern", "type", "bytes", "nodes"
    );
    for s in services {
        println!(
            "  {:<28} {:<18} {:<24} {:>8} {:>6}",
            s.name,
            s.pattern,
            s.payload_type,
            if s.payload_size > 0 {
                s.payload_size.to_string()
            } else {
                String::new()
            },
            s.nodes.map(|n| n.to_string()).unwrap_or_default()
        );
    }
}

/// How long `cel clean --domain` keeps at a domain whose files another cleaner is removing.
const CLEAN_PATIENCE: std::time::Duration = std::time::Duration::from_secs(3);

/// `cel clean --domain D` (a domain without live nodes) or `cel clean --dead`.
pub fn clean(domain: Option<&str>, dead: bool) -> ExitCode {
    match domain {
        Some(d) if !dead => clean_domain(d),
        _ => clean_dead(),
    }
}

fn clean_domain(domain: &str) -> ExitCode {
    let domain = match parse_domain(domain) {
        Ok(d) => d,
        Err(code) => return code,
    };
    let config = match domain.iceoryx_config() {
        Ok(c) => c,
        Err(e) => return bad_input(e),
    };
    let (alive, _, _) = cleanup::node_counts(&config);
    if alive > 0 {
        eprintln!("cel: domain '{domain}' has {alive} live nodes; stop them first (cel status --domain {domain})");
        return ExitCode::from(code::RUN_FAILED);
    }
    let done = cleanup::clean_domain_patiently(&domain, &config, CLEAN_PATIENCE);
    println!(
        "domain '{domain}': removed {} dead nodes and {} files",
        done.report.dead_nodes, done.report.files
    );
    if done.left.is_empty() {
        return ExitCode::from(code::OK);
    }
    if done.alive > 0 {
        eprintln!(
            "cel: domain '{domain}' has {} live nodes again; {} of its files stay",
            done.alive,
            done.left.len()
        );
    } else {
        eprintln!(
            "cel: {} files of domain '{domain}' are still there after {:?}, e.g. {}",
            done.left.len(),
            CLEAN_PATIENCE,
            done.left[0].display()
        );
    }
    ExitCode::from(code::RUN_FAILED)
}

fn clean_dead() -> ExitCode {
    let removed = cleanup::remove_dead_domains(None);
    for d in &removed {
        println!(
            "domain '{}': no live node; removed {} dead nodes and {} files",
            d.domain, d.dead_nodes, d.files
        );
    }
    if removed.is_empty() {
        println!("no dead domain left files behind");
    }
    ExitCode::from(code::OK)
}

// What `cel sim render` draws (no doc comment: the subcommand's help is main.rs's).
#[derive(clap::Args)]
pub struct RenderArgs {
    /// Scenario file.
    #[arg(long, default_value = "scenarios/test-1.toml")]
    scenario: PathBuf,
    /// Override a scenario parameter: KEY=VALUE (repeatable).
    #[arg(long = "set")]
    set: Vec<String>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Number of camera images to write.
    #[arg(long, default_value_t = 4)]
    frames: usize,
    /// Steps between two images.
    #[arg(long, default_value_t = 90)]
    every: usize,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

/// `cel sim render`: camera PNGs and a top-down map of an episode.
pub fn sim_render(a: &RenderArgs) -> ExitCode {
    match crate::sim_render::render(&a.scenario, &a.set, a.seed, a.frames, a.every, &a.out) {
        Ok(r) => {
            println!(
                "{} frames and {} written to {} (episode {} after {} steps)",
                r.frames_written,
                r.map.display(),
                a.out.display(),
                r.status,
                r.steps
            );
            ExitCode::from(code::OK)
        }
        Err(e) => bad_input(e),
    }
}

/// `cel check`: a pipeline file loaded and listed, nothing run.
pub fn check(pipeline: &Path) -> ExitCode {
    match Pipeline::load(pipeline) {
        Ok(p) => {
            println!("{}: pipeline '{}' is valid", pipeline.display(), p.name);
            for s in &p.stages {
                println!("  {:<11} {}", s.role.name(), s.program.display());
            }
            ExitCode::from(code::OK)
        }
        Err(e) => {
            eprintln!("cel: {e}");
            ExitCode::from(code::BAD_INPUT)
        }
    }
}
