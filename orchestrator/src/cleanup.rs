//! Leaving /dev/shm and /tmp/iceoryx2 (and the socket directory of `--transport uds`) as we
//! found them.
//!
//! iceoryx2 removes a node's resources when the node is dropped, and a new node cleans up dead
//! ones; but a SIGKILLed process leaves its files until someone removes them, and even a clean
//! exit leaves one `global_mgmt` file per prefix. Every domain has its own prefix
//! (`cel_<domain>_`), so the supervisor can remove exactly its own files once its processes
//! are gone.

use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use shared_types::Domain;
use std::path::{Path, PathBuf};

/// Where iceoryx2 keeps its files on Linux.
pub const SHM_DIR: &str = "/dev/shm";
/// iceoryx2's root path (the `root_path` of the default configuration).
pub fn iceoryx_root(config: &Config) -> PathBuf {
    PathBuf::from(config.global.root_path().to_string())
}

/// Counts of what a cleanup removed.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct CleanupReport {
    pub dead_nodes: usize,
    pub files: usize,
}

/// Nodes of a domain by state: (alive, dead, any other state, e.g. one being created).
pub fn node_counts(config: &Config) -> (usize, usize, usize) {
    let (mut alive, mut dead, mut other) = (0, 0, 0);
    let _ = Node::<ipc::Service>::list(config, |state| {
        match state {
            NodeState::Alive(_) => alive += 1,
            NodeState::Dead(_) => dead += 1,
            _ => other += 1,
        }
        CallbackProgression::Continue
    });
    (alive, dead, other)
}

/// Removes the stale resources of every dead node of the domain.
pub fn remove_dead_nodes(config: &Config) -> usize {
    let mut dead = Vec::new();
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    });
    dead.into_iter()
        .filter(|view| view.clone().try_remove_stale_resources().is_ok())
        .count()
}

/// Removes every file of `domain` under /dev/shm and the iceoryx2 root. Call only when no node
/// of the domain is alive; the caller checks that.
pub fn remove_domain_files(domain: &Domain, config: &Config) -> usize {
    let prefix = domain.file_prefix();
    let mut removed = remove_prefixed(Path::new(SHM_DIR), &prefix, false);
    removed += remove_prefixed(&iceoryx_root(config), &prefix, true);
    removed + remove_socket_dir(domain)
}

/// Removes the domain's socket directory (`cel run --transport uds`) with the sockets that
/// publishers killed before their exit left in it.
fn remove_socket_dir(domain: &Domain) -> usize {
    let dir = domain.socket_dir();
    let mut removed = 0;
    for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
        if std::fs::remove_file(entry.path()).is_ok() {
            removed += 1;
        }
    }
    if std::fs::remove_dir(&dir).is_ok() {
        removed += 1;
    }
    removed
}

fn remove_prefixed(dir: &Path, prefix: &str, recurse: bool) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name();
        let name = name.to_string_lossy();
        let Ok(kind) = entry.file_type() else {
            continue;
        };
        if kind.is_dir() {
            if recurse {
                let n = remove_prefixed(&path, prefix, true);
                removed += n;
                // A node's own directory (named by its id) that held only our files.
                if n > 0 && name.chars().all(|c| c.is_ascii_digit()) {
                    let _ = std::fs::remove_dir(&path);
                }
            }
        } else if name.starts_with(prefix) && std::fs::remove_file(&path).is_ok() {
            removed += 1;
        }
    }
    removed
}

/// Files of `domain` still present (for tests and `cel clean --check`).
pub fn domain_files(domain: &Domain, config: &Config) -> Vec<PathBuf> {
    let prefix = domain.file_prefix();
    let mut found = Vec::new();
    collect_prefixed(Path::new(SHM_DIR), &prefix, false, &mut found);
    collect_prefixed(&iceoryx_root(config), &prefix, true, &mut found);
    // The socket directory of the copying transport, and whatever it still holds.
    let sockets = domain.socket_dir();
    if sockets.exists() {
        found.extend(
            std::fs::read_dir(&sockets)
                .into_iter()
                .flatten()
                .flatten()
                .map(|e| e.path()),
        );
        found.push(sockets);
    }
    found
}

fn collect_prefixed(dir: &Path, prefix: &str, recurse: bool, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        match entry.file_type() {
            Ok(k) if k.is_dir() && recurse => collect_prefixed(&path, prefix, true, out),
            Ok(k) if k.is_dir() => {}
            Ok(_) if entry.file_name().to_string_lossy().starts_with(prefix) => out.push(path),
            _ => {}
        }
    }
}

/// Cleanup of a domain: the stale resources of its dead nodes, and, once no node of the
/// domain is alive any more, every file left with its prefix. While some process outside the
/// supervisor (an observer, a user's stage) is still alive in the domain, its files stay.
pub fn clean_domain(domain: &Domain, config: &Config) -> CleanupReport {
    let dead_nodes = remove_dead_nodes(config);
    let (alive, _, _) = node_counts(config);
    let files = if alive == 0 {
        remove_domain_files(domain, config)
    } else {
        0
    };
    CleanupReport { dead_nodes, files }
}

/// What a patient cleanup did and what it could not remove.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct PatientCleanup {
    pub report: CleanupReport,
    /// Files of the domain still present when it gave up (empty on success).
    pub left: Vec<PathBuf>,
    /// Live nodes of the domain when it gave up (their files are not ours to remove).
    pub alive: usize,
}

/// How long a domain must stay without files before a patient cleanup calls it clean.
const SETTLE: std::time::Duration = std::time::Duration::from_millis(100);

/// Cleans `domain` again and again until none of its files has been there for a moment, or
/// `patience` has passed. One pass is not always enough: another process may be cleaning the
/// same dead domain at that moment (the start-of-run sweep of a `cel run` in another domain),
/// and what it holds or has yet to finish is not gone when the first pass is done. A live node's
/// files are never removed (`clean_domain` checks), so waiting on a live domain only waits.
pub fn clean_domain_patiently(
    domain: &Domain,
    config: &Config,
    patience: std::time::Duration,
) -> PatientCleanup {
    let start = std::time::Instant::now();
    let mut total = CleanupReport::default();
    let mut quiet_since: Option<std::time::Instant> = None;
    loop {
        let report = clean_domain(domain, config);
        total.dead_nodes += report.dead_nodes;
        total.files += report.files;
        let left = domain_files(domain, config);
        let now = std::time::Instant::now();
        if left.is_empty() {
            let since = *quiet_since.get_or_insert(now);
            if now.duration_since(since) >= SETTLE {
                return PatientCleanup {
                    report: total,
                    left,
                    alive: 0,
                };
            }
        } else {
            quiet_since = None;
        }
        if now.duration_since(start) >= patience {
            let (alive, _, _) = node_counts(config);
            return PatientCleanup {
                report: total,
                left,
                alive,
            };
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// Every domain with files under /dev/shm or the iceoryx2 root (`cel_<domain>_...`).
pub fn domains_with_files() -> Vec<Domain> {
    let mut names = std::collections::BTreeSet::new();
    let mut scan = |dir: &Path| {
        if let Ok(entries) = std::fs::read_dir(dir) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if let Some(rest) = name.strip_prefix("cel_") {
                    if let Some((domain, _)) = rest.split_once('_') {
                        names.insert(domain.to_string());
                    }
                }
            }
        }
    };
    scan(Path::new(SHM_DIR));
    scan(&iceoryx_root(&Config::default()));
    names
        .into_iter()
        .filter_map(|n| Domain::new(&n).ok())
        .collect()
}

/// How long the files of a domain without any node must have been left alone before they
/// count as a dead run's (far longer than a node takes to be created).
const ORPHAN_AGE: std::time::Duration = std::time::Duration::from_secs(120);

/// Whether the domain has files and none of them was modified within `age`.
fn untouched_for(domain: &Domain, config: &Config, age: std::time::Duration) -> bool {
    let files = domain_files(domain, config);
    !files.is_empty()
        && files.iter().all(|f| {
            std::fs::metadata(f)
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.elapsed().ok())
                .is_some_and(|e| e >= age)
        })
}

/// What `remove_dead_domains` removed of one domain.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeadDomain {
    pub domain: String,
    pub dead_nodes: usize,
    pub files: usize,
}

/// Removes the files of every domain that has files but no live node (its supervisor and
/// stages are gone: a SIGKILLed `cel`, a crashed test), except `keep`. A domain with a live
/// node is left alone.
pub fn remove_dead_domains(keep: Option<&Domain>) -> Vec<DeadDomain> {
    let mut out = Vec::new();
    for domain in domains_with_files() {
        if keep == Some(&domain) {
            continue;
        }
        let Ok(config) = domain.iceoryx_config() else {
            continue;
        };
        // Dead only when some node is known dead and none is alive or in any other state
        // (a node being created is not yet alive: its domain must not be touched), or when it
        // has no node at all and none of its files changed for a while (what a process killed
        // while it created its node leaves: a lone `..._node..._global_mgmt` file).
        let (alive, dead, other) = node_counts(&config);
        if alive > 0 || other > 0 || (dead == 0 && !untouched_for(&domain, &config, ORPHAN_AGE)) {
            continue;
        }
        let report = clean_domain(&domain, &config);
        if report.files > 0 || report.dead_nodes > 0 {
            out.push(DeadDomain {
                domain: domain.as_str().to_string(),
                dead_nodes: report.dead_nodes,
                files: report.files,
            });
        }
    }
    out
}

/// Refuses a domain with a live node (a harness needs the candidate's services to be the ones it
/// creates), then removes whatever a dead run left of it. `Err` names the domain and its live
/// nodes.
pub fn require_fresh(domain: &Domain, config: &Config, tool: &str) -> Result<(), String> {
    let (alive, _, _) = node_counts(config);
    if alive > 0 {
        return Err(format!(
            "domain '{domain}' is in use ({alive} live nodes): {tool} needs a fresh domain"
        ));
    }
    clean_domain(domain, config);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file in /dev/shm named as `domain`'s, last modified `age_s` ago.
    fn orphan_file(domain: &Domain, age_s: i64) -> PathBuf {
        let path = Path::new(SHM_DIR).join(format!(
            "{}{}_node.0_10_0.global_mgmt",
            domain.file_prefix(),
            "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5"
        ));
        std::fs::write(&path, [0u8; 16]).expect("write /dev/shm");
        let then = libc::timespec {
            tv_sec: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs() as i64)
                .unwrap_or(0)
                - age_s,
            tv_nsec: 0,
        };
        let times = [then, then];
        let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).expect("path");
        // SAFETY: `c` is a NUL-terminated path and `times` holds the two timespecs utimensat
        // reads.
        let rc = unsafe { libc::utimensat(libc::AT_FDCWD, c.as_ptr(), times.as_ptr(), 0) };
        assert_eq!(rc, 0, "utimensat");
        path
    }

    #[test]
    fn a_domain_without_nodes_is_dead_only_once_its_files_are_old() {
        let pid = std::process::id();
        let old = Domain::new(&format!("t-orphan-old-{pid}")).expect("domain");
        let new = Domain::new(&format!("t-orphan-new-{pid}")).expect("domain");
        let old_file = orphan_file(&old, 600);
        let new_file = orphan_file(&new, 0);
        let removed = remove_dead_domains(None);
        let names: Vec<&str> = removed.iter().map(|d| d.domain.as_str()).collect();
        let _ = std::fs::remove_file(&new_file);
        assert!(names.contains(&old.as_str()), "{names:?}");
        assert!(!old_file.exists(), "the old orphan's file is removed");
        assert!(
            !names.contains(&new.as_str()),
            "a domain whose node may be being created is left alone: {names:?}"
        );
    }

    #[test]
    fn a_patient_clean_also_removes_what_is_still_there_after_its_first_pass() {
        let domain = Domain::new(&format!("t-patient-{}", std::process::id())).expect("domain");
        let config = domain.iceoryx_config().expect("config");
        let first = orphan_file(&domain, 0);
        // Plays the other cleaner: once the first file is gone, a second one is still there.
        let late = Path::new(SHM_DIR).join(format!("{}late.dynamic", domain.file_prefix()));
        let writer = {
            let late = late.clone();
            std::thread::spawn(move || {
                let end = std::time::Instant::now() + std::time::Duration::from_secs(5);
                while first.exists() && std::time::Instant::now() < end {
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
                std::fs::write(&late, [0u8; 8]).expect("write /dev/shm");
            })
        };
        let done = clean_domain_patiently(&domain, &config, std::time::Duration::from_secs(3));
        writer.join().expect("writer");
        let _ = std::fs::remove_file(&late);
        assert!(done.left.is_empty(), "{:?}", done.left);
        assert_eq!(done.alive, 0);
        assert!(done.report.files >= 2, "{:?}", done.report);
    }
}
