//! `cel bench`: the real pipeline in realtime at 30 fps, every process restricted to given
//! CPUs and optionally under a CPU quota, and the latency report (docs/benchmarks.md).
//!
//! - CPUs: the supervisor pins itself (`sched_setaffinity`) before it spawns the stages, and
//!   every stage inherits the mask across fork and exec.
//! - Quota: the supervisor moves itself into a fresh cgroup with `cpu.max` (cgroup v2) or
//!   `cpu.cfs_quota_us` / `cpu.cfs_period_us` (cgroup v1, as on this machine) before it spawns
//!   the stages, which inherit the group; the quota covers all of them together. The group is
//!   removed when the report is done.

use crate::metrics::Percentiles;
use crate::run::RunSummary;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Why a bench could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error("--cpus {0}: expected CPU numbers and ranges, e.g. 0 or 0,1 or 0-3")]
    BadCpuList(String),
    #[error("--cpus {list}: this machine has CPUs 0 to {last}")]
    NoSuchCpu { list: String, last: usize },
    #[error("cannot restrict the pipeline to CPUs {list}: {source}")]
    Affinity {
        list: String,
        source: std::io::Error,
    },
    #[error("--cpu-quota {0}: expected a percentage of one core above 0 (e.g. 50, or 150 for one and a half cores)")]
    BadQuota(f64),
    #[error("no CPU quota possible here: neither cgroup v2 (/sys/fs/cgroup/cgroup.controllers with cpu) nor cgroup v1's cpu controller (/sys/fs/cgroup/cpu) is usable")]
    NoCgroup,
    #[error("cgroup {path}: {source}")]
    Cgroup {
        path: String,
        source: std::io::Error,
    },
}

/// `0,2-3` -> [0, 2, 3].
pub fn parse_cpu_list(list: &str) -> Result<Vec<usize>, BenchError> {
    let bad = || BenchError::BadCpuList(list.to_string());
    let mut cpus = Vec::new();
    for part in list.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (usize, usize) = (
                    a.trim().parse().map_err(|_| bad())?,
                    b.trim().parse().map_err(|_| bad())?,
                );
                if a > b {
                    return Err(bad());
                }
                cpus.extend(a..=b);
            }
            None => cpus.push(part.parse().map_err(|_| bad())?),
        }
    }
    if cpus.is_empty() {
        return Err(bad());
    }
    cpus.sort_unstable();
    cpus.dedup();
    Ok(cpus)
}

/// [0, 2, 3] -> `0,2,3`: a CPU list as `--cpus` and `cpus = "..."` take it.
pub fn cpu_list_text(cpus: &[usize]) -> String {
    cpus.iter()
        .map(|c| c.to_string())
        .collect::<Vec<_>>()
        .join(",")
}

/// Every CPU of `cpus` (read from `list`) exists on this machine.
pub fn check_cpus_exist(cpus: &[usize], list: &str) -> Result<(), BenchError> {
    let available = std::thread::available_parallelism().map_or(1, |n| n.get());
    let online = num_cpus_configured().max(available);
    if cpus
        .iter()
        .any(|&c| c >= online || c >= libc::CPU_SETSIZE as usize)
    {
        return Err(BenchError::NoSuchCpu {
            list: list.to_string(),
            last: online - 1,
        });
    }
    Ok(())
}

/// The CPUs this process may run on (its `sched_getaffinity` mask), in order.
pub fn allowed_cpus() -> Result<Vec<usize>, BenchError> {
    // SAFETY: a zeroed cpu_set_t is the empty set; sched_getaffinity writes at most
    // size_of::<cpu_set_t>() bytes into it, and CPU_ISSET reads inside it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Err(BenchError::Affinity {
                list: "(this process's own)".into(),
                source: std::io::Error::last_os_error(),
            });
        }
        Ok((0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect())
    }
}

/// `cel bench --pin-stages`: stage i of the data flow on `cpus[i mod n]`, one CPU each.
pub fn pin_stages_round_robin(pipeline: &mut crate::pipeline::Pipeline, cpus: &[usize]) {
    if cpus.is_empty() {
        return;
    }
    for (i, s) in pipeline.stages.iter_mut().enumerate() {
        s.cpus = Some(vec![cpus[i % cpus.len()]]);
    }
}

/// Restricts the calling thread (and so every process it spawns from now on) to `cpus`.
pub fn pin_to_cpus(cpus: &[usize], list: &str) -> Result<(), BenchError> {
    check_cpus_exist(cpus, list)?;
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET writes inside it (checked above
    // against CPU_SETSIZE); sched_setaffinity reads size_of::<cpu_set_t>() bytes of it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus {
            libc::CPU_SET(c, &mut set);
        }
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(BenchError::Affinity {
                list: list.to_string(),
                source: std::io::Error::last_os_error(),
            });
        }
    }
    Ok(())
}

fn num_cpus_configured() -> usize {
    // SAFETY: sysconf has no preconditions.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_CONF) };
    if n > 0 {
        n as usize
    } else {
        1
    }
}

/// A cgroup with a CPU quota that this process has joined; dropping it moves the process back
/// and removes the group (the stages must have exited by then).
#[derive(Debug)]
pub struct QuotaGroup {
    dir: PathBuf,
    parent_procs: PathBuf,
    /// "cgroup v2 cpu.max" or "cgroup v1 cpu.cfs_quota_us".
    pub kind: &'static str,
}

impl QuotaGroup {
    /// Creates the group with `percent` % of one core (per 100 ms period) and joins it.
    pub fn join(percent: f64) -> Result<QuotaGroup, BenchError> {
        if !(percent.is_finite() && percent > 0.0) {
            return Err(BenchError::BadQuota(percent));
        }
        let period_us: u64 = 100_000;
        let quota_us = ((percent / 100.0) * period_us as f64).round().max(1000.0) as u64;
        let name = format!("cel-bench-{}", std::process::id());
        let io = |path: &Path| {
            let path = path.display().to_string();
            move |source| BenchError::Cgroup { path, source }
        };
        let v2 = Path::new("/sys/fs/cgroup");
        let v2_ok = std::fs::read_to_string(v2.join("cgroup.controllers"))
            .is_ok_and(|c| c.split_whitespace().any(|w| w == "cpu"));
        let v1 = Path::new("/sys/fs/cgroup/cpu");
        let (root, kind) = if v2_ok {
            (v2.to_path_buf(), "cgroup v2 cpu.max")
        } else if v1.join("cpu.cfs_quota_us").exists() {
            (v1.to_path_buf(), "cgroup v1 cpu.cfs_quota_us")
        } else {
            return Err(BenchError::NoCgroup);
        };
        let dir = root.join(&name);
        std::fs::create_dir(&dir).map_err(io(&dir))?;
        let group = QuotaGroup {
            dir: dir.clone(),
            parent_procs: root.join("cgroup.procs"),
            kind,
        };
        if v2_ok {
            let f = dir.join("cpu.max");
            std::fs::write(&f, format!("{quota_us} {period_us}")).map_err(io(&f))?;
        } else {
            let f = dir.join("cpu.cfs_period_us");
            std::fs::write(&f, period_us.to_string()).map_err(io(&f))?;
            let f = dir.join("cpu.cfs_quota_us");
            std::fs::write(&f, quota_us.to_string()).map_err(io(&f))?;
        }
        let procs = dir.join("cgroup.procs");
        std::fs::write(&procs, std::process::id().to_string()).map_err(io(&procs))?;
        Ok(group)
    }
}

impl Drop for QuotaGroup {
    fn drop(&mut self) {
        let _ = std::fs::write(&self.parent_procs, std::process::id().to_string());
        let _ = std::fs::remove_dir(&self.dir);
    }
}

/// One stage's line of the report.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct StageLine {
    pub stage: String,
    /// Processing time (receive to send stamp), us.
    pub p50_us: f64,
    pub p99_us: f64,
    pub cpu_percent: f64,
    /// Inputs it skipped (latest wins).
    pub skipped: u64,
}

/// One hop's transport time (send stamp of one stage to the receive stamp of the next), us.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct HopLine {
    pub from: String,
    pub to: String,
    pub p50_us: f64,
    pub p99_us: f64,
}

/// End-to-end latency, capture to the action applied, ms.
#[derive(Debug, Clone, Copy, Default, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct E2e {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

impl From<Percentiles> for E2e {
    fn from(p: Percentiles) -> Self {
        E2e {
            p50: p.p50,
            p90: p.p90,
            p99: p.p99,
            p999: p.p999,
            max: p.max,
        }
    }
}

/// The report `cel bench` prints and writes (`--json`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct BenchReport {
    pub pipeline: String,
    pub scenario: String,
    pub cpus: Option<Vec<usize>>,
    pub cpu_quota_percent: Option<f64>,
    pub frames: u64,
    pub e2e_ms: E2e,
    pub deadline_misses: u64,
    pub deadline_miss_percent: f64,
    /// Inputs skipped by all stages together.
    pub drops: u64,
    pub stages: Vec<StageLine>,
    pub transport_us: Vec<HopLine>,
    /// Transport (sum of the hops' p50) as a share of the end-to-end p50.
    pub transport_share_of_e2e_p50: f64,
    /// CPU % of one core per process, the supervisor's own excluded.
    pub cpu_percent: Vec<(String, f64)>,
    pub e2e_histogram_bin_ms: f64,
    pub e2e_histogram: Vec<u64>,
    pub run_dir: String,
    /// How the stages waited for their inputs (`block`, `spin:US`, or per stage).
    #[serde(default)]
    pub wait: String,
    /// How the data services travelled (`iceoryx2` or `uds`, `cel bench --transport`).
    #[serde(default)]
    pub transport: String,
    /// The stages pinned by the pipeline's `cpus` (`memory=1, policy=0`; empty: none).
    #[serde(default)]
    pub stage_cpus: String,
}

/// The stages the pipeline pins (`[stages.X] cpus`), as `role=list` pairs; empty if none.
pub fn describe_stage_cpus(pipeline: &crate::pipeline::Pipeline) -> String {
    pipeline
        .stages
        .iter()
        .filter_map(|s| {
            s.cpus
                .as_ref()
                .map(|c| format!("{}={}", s.role.name(), cpu_list_text(c)))
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// The stages' wait strategies in a few words: one strategy if all share it, else per stage.
pub fn describe_wait(pipeline: &crate::pipeline::Pipeline) -> String {
    let first = pipeline.stages.first().map(|s| s.wait);
    if pipeline.stages.iter().all(|s| Some(s.wait) == first) {
        first.map(|w| w.to_string()).unwrap_or_default()
    } else {
        pipeline
            .stages
            .iter()
            .map(|s| format!("{}={}", s.role.name(), s.wait))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

impl BenchReport {
    pub fn from_summary(
        s: &RunSummary,
        cpus: Option<Vec<usize>>,
        quota: Option<f64>,
    ) -> BenchReport {
        let stages: Vec<StageLine> = s
            .stages
            .iter()
            .map(|st| StageLine {
                stage: st.stage.clone(),
                p50_us: st.latency_us.p50,
                p99_us: st.latency_us.p99,
                cpu_percent: st.cpu_percent,
                skipped: st.skipped,
            })
            .collect();
        let hops: Vec<HopLine> = s
            .hops
            .iter()
            .map(|h| HopLine {
                from: h.from.clone(),
                to: h.to.clone(),
                p50_us: h.latency_us.p50,
                p99_us: h.latency_us.p99,
            })
            .collect();
        let transport_ms: f64 = hops.iter().map(|h| h.p50_us).sum::<f64>() / 1e3;
        BenchReport {
            pipeline: s.pipeline.clone(),
            scenario: s.scenario.clone(),
            cpus,
            cpu_quota_percent: quota,
            frames: s.frames,
            e2e_ms: s.e2e_ms.into(),
            deadline_misses: s.deadline_misses,
            deadline_miss_percent: if s.frames > 0 {
                100.0 * s.deadline_misses as f64 / s.frames as f64
            } else {
                0.0
            },
            drops: stages.iter().map(|st| st.skipped).sum(),
            transport_share_of_e2e_p50: if s.e2e_ms.p50 > 0.0 {
                transport_ms / s.e2e_ms.p50
            } else {
                0.0
            },
            cpu_percent: stages
                .iter()
                .map(|st| (st.stage.clone(), st.cpu_percent))
                .collect(),
            stages,
            transport_us: hops,
            e2e_histogram_bin_ms: crate::run::E2E_BIN_MS,
            e2e_histogram: s.e2e_histogram.clone(),
            run_dir: s.run_dir.clone(),
            wait: String::new(),
            transport: String::new(),
            stage_cpus: String::new(),
        }
    }

    /// `CPUs` of the set-up line: the bench's set, and the stages pinned within it.
    pub fn cpus_label(&self) -> String {
        let all = self
            .cpus
            .as_deref()
            .map(cpu_list_text)
            .unwrap_or_else(|| "all".into());
        if self.stage_cpus.is_empty() {
            all
        } else {
            format!("{all} (stages pinned: {})", self.stage_cpus)
        }
    }

    /// The data transport; reports written before `--transport` existed used iceoryx2.
    pub fn transport_label(&self) -> &str {
        if self.transport.is_empty() {
            "iceoryx2"
        } else {
            &self.transport
        }
    }

    /// How the stages waited; reports written before wait strategies existed say nothing,
    /// and then they blocked.
    pub fn wait_label(&self) -> &str {
        if self.wait.is_empty() {
            "block"
        } else {
            &self.wait
        }
    }

    /// The markdown report: the set-up line, end to end, per stage and per hop.
    pub fn render_markdown(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "# cel bench: {} on {}, realtime 30 fps, {} frames, transport {}, wait {}, CPUs {}, quota {}\n",
            self.pipeline,
            self.scenario,
            self.frames,
            self.transport_label(),
            self.wait_label(),
            self.cpus_label(),
            self.cpu_quota_percent
                .map(|q| format!("{q} % of one core"))
                .unwrap_or_else(|| "none".into())
        );
        let e = &self.e2e_ms;
        let _ = writeln!(
            out,
            "| end to end (capture to action applied) | p50 | p90 | p99 | p99.9 | max |\n|---|---:|---:|---:|---:|---:|\n| ms | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
            e.p50, e.p90, e.p99, e.p999, e.max
        );
        let _ = writeln!(
            out,
            "Deadline misses: {} of {} frames ({:.2} %); inputs dropped (latest wins): {}; transport {:.1} % of the end-to-end p50.\n",
            self.deadline_misses,
            self.frames,
            self.deadline_miss_percent,
            self.drops,
            100.0 * self.transport_share_of_e2e_p50
        );
        let _ = writeln!(
            out,
            "| stage | compute p50 (us) | compute p99 (us) | CPU % of a core | skipped |\n|---|---:|---:|---:|---:|"
        );
        for s in &self.stages {
            let _ = writeln!(
                out,
                "| {} | {:.1} | {:.1} | {:.1} | {} |",
                s.stage, s.p50_us, s.p99_us, s.cpu_percent, s.skipped
            );
        }
        let _ = writeln!(
            out,
            "\n| hop (transport) | p50 (us) | p99 (us) |\n|---|---:|---:|"
        );
        for h in &self.transport_us {
            let _ = writeln!(
                out,
                "| {} -> {} | {:.1} | {:.1} |",
                h.from, h.to, h.p50_us, h.p99_us
            );
        }
        out
    }

    /// The end-to-end latency histogram as SVG (bins up to the p99.9's, the rest folded into
    /// the last bar).
    pub fn histogram_svg(&self) -> String {
        let bin = self.e2e_histogram_bin_ms;
        let last = self
            .e2e_histogram
            .iter()
            .rposition(|&c| c > 0)
            .unwrap_or(0)
            .max(((self.e2e_ms.p999 / bin).ceil() as usize).min(self.e2e_histogram.len()))
            .max(8);
        let bars: Vec<u64> = self.e2e_histogram.iter().take(last + 1).copied().collect();
        let top = bars.iter().copied().max().unwrap_or(1).max(1) as f64;
        let (w, h, left, bottom) = (720.0, 360.0, 60.0, 40.0);
        let bw = (w - left - 20.0) / bars.len().max(1) as f64;
        let mut svg = String::new();
        let _ = write!(
            svg,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12"><rect width="{w}" height="{h}" fill="white"/>"#
        );
        let _ = write!(
            svg,
            r#"<text x="{}" y="18" text-anchor="middle">End-to-end latency, {} frames (p50 {:.2} ms, p99 {:.2} ms)</text>"#,
            w / 2.0,
            self.frames,
            self.e2e_ms.p50,
            self.e2e_ms.p99
        );
        for (i, &c) in bars.iter().enumerate() {
            let bh = (h - bottom - 30.0) * c as f64 / top;
            let _ = write!(
                svg,
                r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="#4a78b5"/>"##,
                left + i as f64 * bw,
                h - bottom - bh,
                (bw - 1.0).max(0.5),
                bh
            );
        }
        let ticks = 8;
        for t in 0..=ticks {
            let x = left + (bars.len() as f64 * bw) * t as f64 / ticks as f64;
            let ms = bars.len() as f64 * bin * t as f64 / ticks as f64;
            let _ = write!(
                svg,
                r#"<text x="{x:.1}" y="{:.1}" text-anchor="middle">{ms:.1}</text>"#,
                h - bottom + 16.0
            );
        }
        let _ = write!(
            svg,
            r#"<text x="{}" y="{}" text-anchor="middle">ms</text><text x="14" y="{}" transform="rotate(-90 14 {})" text-anchor="middle">frames</text></svg>"#,
            w / 2.0,
            h - 6.0,
            h / 2.0,
            h / 2.0
        );
        svg
    }
}

/// `cel bench --compare A B`: the figures of two reports side by side, with B / A.
pub fn render_comparison(a: &BenchReport, b: &BenchReport, an: &str, bn: &str) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "A: {an} (transport {}, wait {}, CPUs {}, {} frames); B: {bn} (transport {}, wait {}, CPUs {}, {} frames)\n",
        a.transport_label(),
        a.wait_label(),
        a.cpus_label(),
        a.frames,
        b.transport_label(),
        b.wait_label(),
        b.cpus_label(),
        b.frames
    );
    let _ = writeln!(
        out,
        "| figure | {an} | {bn} | B / A |\n|---|---:|---:|---:|"
    );
    let mut row = |name: &str, x: f64, y: f64| {
        let ratio = if x != 0.0 {
            format!("{:.2}", y / x)
        } else {
            "-".into()
        };
        let _ = writeln!(out, "| {name} | {x:.3} | {y:.3} | {ratio} |");
    };
    row("e2e p50 (ms)", a.e2e_ms.p50, b.e2e_ms.p50);
    row("e2e p90 (ms)", a.e2e_ms.p90, b.e2e_ms.p90);
    row("e2e p99 (ms)", a.e2e_ms.p99, b.e2e_ms.p99);
    row("e2e p99.9 (ms)", a.e2e_ms.p999, b.e2e_ms.p999);
    row("e2e max (ms)", a.e2e_ms.max, b.e2e_ms.max);
    row(
        "deadline misses (%)",
        a.deadline_miss_percent,
        b.deadline_miss_percent,
    );
    row("drops", a.drops as f64, b.drops as f64);
    row(
        "transport, % of e2e p50",
        100.0 * a.transport_share_of_e2e_p50,
        100.0 * b.transport_share_of_e2e_p50,
    );
    let cpu = |r: &BenchReport| r.cpu_percent.iter().map(|(_, c)| c).sum::<f64>();
    row("CPU, all stages (% of a core)", cpu(a), cpu(b));
    for sa in &a.stages {
        if let Some(sb) = b.stages.iter().find(|s| s.stage == sa.stage) {
            row(&format!("{} p50 (us)", sa.stage), sa.p50_us, sb.p50_us);
            row(&format!("{} p99 (us)", sa.stage), sa.p99_us, sb.p99_us);
            row(
                &format!("{} CPU (%)", sa.stage),
                sa.cpu_percent,
                sb.cpu_percent,
            );
        }
    }
    for ha in &a.transport_us {
        if let Some(hb) = b
            .transport_us
            .iter()
            .find(|h| h.from == ha.from && h.to == ha.to)
        {
            row(
                &format!("{} -> {} p50 (us)", ha.from, ha.to),
                ha.p50_us,
                hb.p50_us,
            );
            row(
                &format!("{} -> {} p99 (us)", ha.from, ha.to),
                ha.p99_us,
                hb.p99_us,
            );
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists_take_numbers_and_ranges() {
        assert_eq!(parse_cpu_list("0").unwrap(), vec![0]);
        assert_eq!(parse_cpu_list("1,0-2").unwrap(), vec![0, 1, 2]);
        assert!(parse_cpu_list("").is_err());
        assert!(parse_cpu_list("2-1").is_err());
        assert!(parse_cpu_list("a").is_err());
    }

    #[test]
    fn pinned_stages_take_the_cpus_in_turn_in_data_flow_order() {
        let text: String = shared_types::StageId::PIPELINE
            .iter()
            .map(|r| format!("[stages.{}]\ncommand = \"/bin/sh\"\n", r.name()))
            .collect();
        let mut p = crate::pipeline::Pipeline::parse(Path::new("p.toml"), &text).unwrap();
        pin_stages_round_robin(&mut p, &[2, 5]);
        let cpus: Vec<_> = p.stages.iter().map(|s| s.cpus.clone().unwrap()).collect();
        assert_eq!(cpus, [vec![2], vec![5], vec![2], vec![5], vec![2]]);
        assert_eq!(
            describe_stage_cpus(&p),
            "simulator=2, perception=5, memory=2, cognition=5, policy=2"
        );
        assert!(!allowed_cpus().unwrap().is_empty());
    }

    #[test]
    fn a_cpu_that_does_not_exist_is_refused() {
        assert!(matches!(
            pin_to_cpus(&[100_000], "100000"),
            Err(BenchError::NoSuchCpu { .. })
        ));
    }

    #[test]
    fn a_report_names_its_transport_and_the_comparison_shows_both() {
        let mut a = BenchReport {
            pipeline: "CEL(Rules)".into(),
            scenario: "test-1".into(),
            cpus: None,
            cpu_quota_percent: None,
            frames: 900,
            e2e_ms: E2e::default(),
            deadline_misses: 0,
            deadline_miss_percent: 0.0,
            drops: 0,
            stages: Vec::new(),
            transport_us: vec![HopLine {
                from: "simulator".into(),
                to: "perception".into(),
                p50_us: 50.0,
                p99_us: 100.0,
            }],
            transport_share_of_e2e_p50: 0.0,
            cpu_percent: Vec::new(),
            e2e_histogram_bin_ms: 0.25,
            e2e_histogram: Vec::new(),
            run_dir: String::new(),
            wait: String::new(),
            transport: String::new(),
            stage_cpus: String::new(),
        };
        // A report from before --transport existed: iceoryx2.
        let mut json = serde_json::to_value(&a).unwrap();
        json.as_object_mut().unwrap().remove("transport");
        let old: BenchReport = serde_json::from_value(json).unwrap();
        assert_eq!(old.transport_label(), "iceoryx2");
        let mut b = a.clone();
        b.transport = "uds".into();
        b.transport_us[0].p50_us = 400.0;
        a.transport = "iceoryx2".into();
        assert!(b.render_markdown().contains("transport uds"));
        let text = render_comparison(&a, &b, "a.json", "b.json");
        assert!(
            text.contains("transport iceoryx2") && text.contains("transport uds"),
            "{text}"
        );
        assert!(
            text.contains("| simulator -> perception p50 (us) | 50.000 | 400.000 | 8.00 |"),
            "{text}"
        );
    }

    #[test]
    fn a_quota_that_is_not_positive_is_refused() {
        assert!(matches!(
            QuotaGroup::join(0.0),
            Err(BenchError::BadQuota(_))
        ));
        assert!(matches!(
            QuotaGroup::join(f64::NAN),
            Err(BenchError::BadQuota(_))
        ));
    }
}
