//! The `cel-perception` process end to end over iceoryx2: this test plays the simulator
//! (frames, templates) and the memory (a similarity subscriber) in a domain of its own.

use cel_perception::synthetic::{
    paste, target_sprite, template_image, terrain, Image, Rng, Sprite,
};
use cel_stage::{CommonArgs, Input, Output, Stage};
use shared_types::*;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const SIDE: usize = 480;

/// The stage process, ended (SIGTERM, then SIGKILL) when dropped.
struct Perception {
    child: Child,
    log: PathBuf,
}

impl Perception {
    fn spawn(domain: &str, tag: &str) -> Self {
        let log =
            std::env::temp_dir().join(format!("cel-perception-{tag}-{}.log", std::process::id()));
        let file = std::fs::File::create(&log).expect("log file");
        let child = Command::new(env!("CARGO_BIN_EXE_cel-perception"))
            .args(["--domain", domain, "--log-level", "info"])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::from(file))
            .spawn()
            .expect("spawn cel-perception");
        Perception { child, log }
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    fn wait_for_log(&self, needle: &str, timeout: Duration) -> bool {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if self.log_text().contains(needle) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }

    fn terminate(&mut self) -> Option<std::process::ExitStatus> {
        // SAFETY: kill has no memory-safety preconditions.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let end = Instant::now() + Duration::from_secs(10);
        while Instant::now() < end {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

impl Drop for Perception {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
        let _ = std::fs::remove_file(&self.log);
    }
}

/// Removes the domain's files from /dev/shm and iceoryx2's directory when dropped (after
/// every process of the domain is gone), as the supervisor does after a run.
struct DomainFiles(String);

impl Drop for DomainFiles {
    fn drop(&mut self) {
        let Ok(domain) = Domain::new(&self.0) else {
            return;
        };
        let prefix = domain.file_prefix();
        fn remove_prefixed(dir: &std::path::Path, prefix: &str) {
            let Ok(entries) = std::fs::read_dir(dir) else {
                return;
            };
            for entry in entries.flatten() {
                let path = entry.path();
                if path.is_dir() {
                    remove_prefixed(&path, prefix);
                } else if entry.file_name().to_string_lossy().starts_with(prefix) {
                    let _ = std::fs::remove_file(&path);
                }
            }
        }
        remove_prefixed(std::path::Path::new("/dev/shm"), &prefix);
        remove_prefixed(std::path::Path::new("/tmp/iceoryx2"), &prefix);
    }
}

fn unique_domain() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("perc-{}-{nanos:x}", std::process::id())
}

fn header(frame_id: u64) -> Header {
    Header {
        run_id: 42,
        episode: 3,
        frame_id,
        capture_ns: monotonic_ns(),
        ..Header::default()
    }
}

fn publish_templates(out: &Output<Templates>, images: &[Image], generation: u32) {
    out.publish(header(0), None, |t| {
        t.count = images.len() as u32;
        t.generation = generation;
        for (slot, img) in t.images.iter_mut().zip(images) {
            slot.width = img.width as u32;
            slot.height = img.height as u32;
            slot.scale = 0.05;
            slot.view_yaw = 0.0;
            slot.pixels[..img.rgb.len()].copy_from_slice(&img.rgb);
        }
    })
    .expect("publish templates");
}

fn pose() -> UavPose {
    UavPose {
        x: 1.5,
        y: -2.0,
        z: 12.0,
        yaw: 0.3,
    }
}

fn camera() -> CameraIntrinsics {
    geometry::intrinsics_for(SIDE as u32, SIDE as u32, 1.2, 0.9)
}

fn publish_frame(out: &Output<Frame>, img: &Image, frame_id: u64) {
    publish_frame_declared(
        out,
        img,
        frame_id,
        img.width as u32,
        img.height as u32,
        img.stride() as u32,
    );
}

/// A frame whose declared geometry may differ from its pixels.
fn publish_frame_declared(
    out: &Output<Frame>,
    img: &Image,
    frame_id: u64,
    width: u32,
    height: u32,
    stride: u32,
) {
    out.publish(header(frame_id), None, |f| {
        f.width = width;
        f.height = height;
        f.stride = stride;
        f.encoding = encoding::RGB8;
        f.pose = pose();
        f.camera = camera();
        f.pixels[..img.rgb.len()].copy_from_slice(&img.rgb);
    })
    .expect("publish frame");
}

/// The next map with this frame id, if one comes within `timeout`.
fn map_for(
    input: &Input<SimilarityMap>,
    frame_id: u64,
    timeout: Duration,
) -> Option<SimilarityMap> {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if let Ok(Some(m)) = input.take_latest() {
            if m.header.frame_id == frame_id {
                return Some(*m);
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    None
}

fn template_set(sprite: &Sprite, seed: u64) -> Vec<Image> {
    let mut rng = Rng::new(seed);
    (0..3)
        .map(|i| template_image(sprite, 64, 1.0, i as f32 * 2.0, &mut rng))
        .collect()
}

#[test]
fn the_stage_maps_frames_against_the_latest_templates_and_survives_bad_frames() {
    let domain = unique_domain();
    let _files = DomainFiles(domain.clone());
    let sim = Stage::start(
        StageId::Simulator,
        "test-simulator",
        &CommonArgs {
            domain: domain.clone(),
            config: None,
            log_level: cel_stage::log::Level::Warn,
            heartbeat_ms: 100,
        },
    )
    .expect("test node");
    let frames: Output<Frame> = sim.output().expect("frame output");
    let templates: Output<Templates> = sim.output().expect("templates output");
    let maps: Input<SimilarityMap> = sim.input().expect("similarity input");

    let mut perception = Perception::spawn(&domain, "e2e");
    assert!(
        perception.wait_for_log("ready", Duration::from_secs(30)),
        "never ready: {}",
        perception.log_text()
    );

    let sprite = target_sprite(48);
    let mut rng = Rng::new(5);
    let mut scene = terrain(SIDE, SIDE, &mut rng);
    paste(&mut scene, &sprite, 300.0, 140.0, 1.0, 0.4);
    let target_block = (300 * GRID / SIDE, 140 * GRID / SIDE);
    let target_index = target_block.1 * GRID + target_block.0;

    // No templates yet: nothing is published, and the log says so once.
    publish_frame(&frames, &scene, 1);
    publish_frame(&frames, &scene, 2);
    assert!(map_for(&maps, 2, Duration::from_millis(500)).is_none());
    assert!(perception.wait_for_log("no templates yet", Duration::from_secs(5)));
    assert_eq!(perception.log_text().matches("no templates yet").count(), 1);

    // Templates arrive: the next frame gets a map, derived from the frame.
    publish_templates(&templates, &template_set(&sprite, 1), 1);
    assert!(perception.wait_for_log("templates generation 1", Duration::from_secs(5)));
    let sent = monotonic_ns();
    publish_frame(&frames, &scene, 3);
    let m = map_for(&maps, 3, Duration::from_secs(5)).expect("a map for frame 3");
    assert_eq!((m.header.run_id, m.header.episode), (42, 3));
    assert_eq!(m.pose, pose());
    assert_eq!(m.camera, camera());
    let stamps = m.header.trace.stamps();
    assert_eq!(stamps.len(), 1);
    assert_eq!(stamps[0].stage, StageId::Perception as u32);
    assert!(stamps[0].recv_ns >= sent && stamps[0].send_ns >= stamps[0].recv_ns);
    let top = (0..GRID_CELLS)
        .max_by(|&a, &b| m.values[a].total_cmp(&m.values[b]))
        .unwrap_or(0);
    let (tc, tr) = (top % GRID, top / GRID);
    assert!(
        tc.abs_diff(target_block.0) <= 1 && tr.abs_diff(target_block.1) <= 1,
        "peak at ({tc},{tr}), target at {target_block:?}"
    );
    assert!(m.values[top] > 0.0 && m.best_template[top] < 3);
    assert_eq!(m.guarded_features, 0);
    let before = m.values[target_index].max(m.values[top]);

    // A frame declaring more bytes than its buffer holds is rejected with a log line, and
    // the stage goes on.
    let (w, h) = (MAX_FRAME_WIDTH as u32, MAX_FRAME_HEIGHT as u32 + 1);
    publish_frame_declared(&frames, &scene, 4, w, h, w * 3);
    assert!(perception.wait_for_log("frame 4 rejected", Duration::from_secs(5)));
    assert!(map_for(&maps, 4, Duration::from_millis(300)).is_none());

    // New templates (another target) are taken up without a restart.
    publish_templates(&templates, &template_set(&sprite.hue_shifted(180.0), 2), 2);
    assert!(perception.wait_for_log("templates generation 2", Duration::from_secs(5)));
    publish_frame(&frames, &scene, 5);
    let m = map_for(&maps, 5, Duration::from_secs(5)).expect("a map for frame 5");
    assert!(
        m.values[target_index].max(m.values[top]) < before,
        "the old target still matches the new templates"
    );

    let status = perception.terminate().expect("stops on SIGTERM");
    assert!(status.success(), "exit {status}: {}", perception.log_text());
    drop((frames, templates, maps, sim));
}
