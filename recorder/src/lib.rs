//! MCAP recording of a pipeline run that Foxglove opens (issue 17; docs/recording.md). No
//! transport code here: [`Recorder`] turns contract messages into MCAP messages; the binary
//! observes the services and feeds it.
//!
//! Channels (topic: schema):
//! - `/camera/image`: `foxglove.RawImage` (rgb8), every `every_nth_frame`-th frame;
//! - `/perception/similarity`, `/memory/fused`: `foxglove.Grid`, the 15x15 maps S_t^raw and
//!   S_t (one float32 field each), placed on the ground under the UAV in frame `uav`;
//! - `/tf`: `foxglove.FrameTransform`s `world` -> `uav` and `world` -> `target` (truth);
//! - `/world`: `foxglove.SceneUpdate` of the obstacles (cylinders), once per episode;
//! - `/cognition/decision`, `/policy/action`, `/truth/episode`, `/latency`: JSON with a
//!   JSON schema of our own (`cel.Decision`, ...);
//! - `/events`: `foxglove.Log`, the stages' lifecycle as their heartbeats show it (ready, a new
//!   process, gone quiet) and the recorder's own notes;
//! - `/cel/contract/<service>` (when asked for): every sample's bytes exactly as the contract
//!   lays them out (docs/stages.md), message encoding `cel-repr-c`, the schema the type's field
//!   table as JSON; what `cel replay` feeds a stage and compares its answers with. With them
//!   the stages' configuration files are attached (`config/<stage>.toml`).
//!
//! Timestamps: the messages' CLOCK_MONOTONIC stamps shifted by the wall clock's offset taken at
//! start, so Foxglove shows the time of day and the channels line up with each other.

use foxglove::messages as fg;
use foxglove::Encode;
use shared_types::{
    Action, Decision, Frame, FusedState, Header, SimilarityMap, Truth, WorldMap, GRID, GRID_CELLS,
};
use std::collections::BTreeMap;
use std::io::{Seek, Write};

/// Why a recording could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("mcap: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("encoding {topic}: {detail}")]
    Encode { topic: &'static str, detail: String },
}

/// What the recorder writes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordOptions {
    /// Every n-th camera frame is written (1 = all).
    pub every_nth_frame: u64,
    /// Past this many bytes of messages, images are no longer written (the small channels go
    /// on); counted as dropped by the cap.
    pub image_cap_bytes: u64,
    /// Ground size of one map cell in the grids, metres (for the 3-D view only).
    pub grid_cell_m: f64,
}

impl Default for RecordOptions {
    fn default() -> Self {
        RecordOptions {
            every_nth_frame: 3,
            image_cap_bytes: 512 * 1024 * 1024,
            grid_cell_m: 1.0,
        }
    }
}

/// Counters of a recording.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RecordStats {
    pub messages: u64,
    pub bytes: u64,
    pub images: u64,
    /// Frames not written because of `every_nth_frame`.
    pub images_skipped: u64,
    /// Frames not written because the size cap was reached.
    pub images_capped: u64,
    /// Samples that never reached the recorder (overwritten in its queue before it read
    /// them), from the gaps in frame ids per service.
    pub dropped: u64,
}

struct Channels {
    image: u16,
    similarity: u16,
    fused: u16,
    tf: u16,
    world: u16,
    decision: u16,
    action: u16,
    episode: u16,
    latency: u16,
    events: u16,
    /// `/cel/contract/<service>`, made on a service's first sample.
    contract: BTreeMap<&'static str, u16>,
}

/// Message encoding of the raw contract channels: the `#[repr(C)]` bytes, little endian.
pub const CONTRACT_ENCODING: &str = "cel-repr-c";

/// The topic of `service`'s raw contract channel.
pub fn contract_topic(service: &str) -> String {
    format!("/cel/contract/{service}")
}

/// The attachment name of a stage's configuration file.
pub fn config_attachment(stage: &str) -> String {
    format!("config/{stage}.toml")
}

/// Writes contract messages into an MCAP file.
pub struct Recorder<W: Write + Seek> {
    writer: mcap::Writer<W>,
    channels: Channels,
    opts: RecordOptions,
    /// Wall clock minus CLOCK_MONOTONIC, ns.
    offset_ns: i128,
    sequence: u32,
    pub stats: RecordStats,
    /// Last frame id seen per channel (episode, frame), for the dropped count.
    last_seen: BTreeMap<u16, (u32, u64)>,
    scratch: Vec<u8>,
}

fn protobuf_schema<T: Encode>(w: &mut mcap::Writer<impl Write + Seek>) -> Result<u16, RecordError> {
    let schema = T::get_schema().ok_or(RecordError::Encode {
        topic: "schema",
        detail: "a Foxglove type without a schema".into(),
    })?;
    Ok(w.add_schema(&schema.name, &schema.encoding, &schema.data)?)
}

/// JSON schemas of the cel channels (our own types).
const DECISION_SCHEMA: &str = r#"{"type":"object","title":"cel.Decision","properties":{"episode":{"type":"integer"},"frame":{"type":"integer"},"mode":{"type":"string"},"anomaly":{"type":"string"},"rule":{"type":"string"},"aem":{"type":"string"},"rule_action":{"type":"integer"}}}"#;
const ACTION_SCHEMA: &str = r#"{"type":"object","title":"cel.Action","properties":{"episode":{"type":"integer"},"frame":{"type":"integer"},"action":{"type":"integer"},"source":{"type":"string"},"q_value":{"type":"number"}}}"#;
const EPISODE_SCHEMA: &str = r#"{"type":"object","title":"cel.EpisodeState","properties":{"episode":{"type":"integer"},"frame":{"type":"integer"},"step":{"type":"integer"},"status":{"type":"string"},"tracking":{"type":"boolean"},"visible_fraction":{"type":"number"},"anomaly_truth":{"type":"integer"},"reward":{"type":"number"}}}"#;
const LATENCY_SCHEMA: &str = r#"{"type":"object","title":"cel.Latency","properties":{"episode":{"type":"integer"},"frame":{"type":"integer"},"e2e_ms":{"type":"number"},"stages_ms":{"type":"object","additionalProperties":{"type":"number"}}}}"#;

impl<W: Write + Seek> Recorder<W> {
    /// Starts a recording into `w`: the header, the schemas and the channels.
    pub fn new(w: W, opts: RecordOptions) -> Result<Self, RecordError> {
        let mut writer = mcap::WriteOptions::new()
            .profile("")
            .library(format!("cel-recorder {}", env!("CARGO_PKG_VERSION")))
            // Small chunks: a recorder killed mid-run leaves every chunk before its last
            // flush readable (docs/recording.md).
            .chunk_size(Some(1 << 20))
            .compression(None)
            .create(w)?;
        let none = BTreeMap::new();
        let raw_image = protobuf_schema::<fg::RawImage>(&mut writer)?;
        let grid = protobuf_schema::<fg::Grid>(&mut writer)?;
        let tf = protobuf_schema::<fg::FrameTransform>(&mut writer)?;
        let scene = protobuf_schema::<fg::SceneUpdate>(&mut writer)?;
        let log = protobuf_schema::<fg::Log>(&mut writer)?;
        let json = |w: &mut mcap::Writer<W>, name: &str, schema: &str| {
            w.add_schema(name, "jsonschema", schema.as_bytes())
        };
        let decision = json(&mut writer, "cel.Decision", DECISION_SCHEMA)?;
        let action = json(&mut writer, "cel.Action", ACTION_SCHEMA)?;
        let episode = json(&mut writer, "cel.EpisodeState", EPISODE_SCHEMA)?;
        let latency = json(&mut writer, "cel.Latency", LATENCY_SCHEMA)?;
        let channels = Channels {
            image: writer.add_channel(raw_image, "/camera/image", "protobuf", &none)?,
            similarity: writer.add_channel(grid, "/perception/similarity", "protobuf", &none)?,
            fused: writer.add_channel(grid, "/memory/fused", "protobuf", &none)?,
            tf: writer.add_channel(tf, "/tf", "protobuf", &none)?,
            world: writer.add_channel(scene, "/world", "protobuf", &none)?,
            decision: writer.add_channel(decision, "/cognition/decision", "json", &none)?,
            action: writer.add_channel(action, "/policy/action", "json", &none)?,
            episode: writer.add_channel(episode, "/truth/episode", "json", &none)?,
            latency: writer.add_channel(latency, "/latency", "json", &none)?,
            events: writer.add_channel(log, "/events", "protobuf", &none)?,
            contract: BTreeMap::new(),
        };
        Ok(Recorder {
            writer,
            channels,
            opts,
            offset_ns: wall_minus_monotonic_ns(),
            sequence: 0,
            stats: RecordStats::default(),
            last_seen: BTreeMap::new(),
            scratch: Vec::with_capacity(1 << 20),
        })
    }

    fn time_of(&self, monotonic_ns: u64) -> u64 {
        (monotonic_ns as i128 + self.offset_ns).max(0) as u64
    }

    fn timestamp(&self, monotonic_ns: u64) -> fg::Timestamp {
        let t = self.time_of(monotonic_ns);
        fg::Timestamp::new((t / 1_000_000_000) as u32, (t % 1_000_000_000) as u32)
    }

    /// Counts the samples of `channel` that did not arrive (gaps in frame ids).
    fn note_sequence(&mut self, channel: u16, h: &Header) {
        let key = (h.episode, h.frame_id);
        if let Some((episode, frame)) = self.last_seen.insert(channel, key) {
            if episode == h.episode && h.frame_id > frame + 1 {
                self.stats.dropped += h.frame_id - frame - 1;
            }
        }
    }

    fn write_raw(&mut self, channel: u16, monotonic_ns: u64) -> Result<(), RecordError> {
        let t = self.time_of(monotonic_ns);
        self.sequence = self.sequence.wrapping_add(1);
        self.writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: channel,
                sequence: self.sequence,
                log_time: t,
                publish_time: t,
            },
            &self.scratch,
        )?;
        self.stats.messages += 1;
        self.stats.bytes += self.scratch.len() as u64;
        Ok(())
    }

    fn write_protobuf<T: Encode>(
        &mut self,
        channel: u16,
        topic: &'static str,
        monotonic_ns: u64,
        message: &T,
    ) -> Result<(), RecordError> {
        self.scratch.clear();
        message
            .encode(&mut self.scratch)
            .map_err(|e| RecordError::Encode {
                topic,
                detail: e.to_string(),
            })?;
        self.write_raw(channel, monotonic_ns)
    }

    fn write_json(
        &mut self,
        channel: u16,
        monotonic_ns: u64,
        value: &serde_json::Value,
    ) -> Result<(), RecordError> {
        self.scratch.clear();
        serde_json::to_writer(&mut self.scratch, value).map_err(|e| RecordError::Encode {
            topic: "json",
            detail: e.to_string(),
        })?;
        self.write_raw(channel, monotonic_ns)
    }

    /// A camera frame: written if it is an n-th one and the cap allows.
    pub fn frame(&mut self, f: &Frame) -> Result<(), RecordError> {
        self.note_sequence(self.channels.image, &f.header);
        if !f
            .header
            .frame_id
            .is_multiple_of(self.opts.every_nth_frame.max(1))
        {
            self.stats.images_skipped += 1;
            return Ok(());
        }
        if self.stats.bytes >= self.opts.image_cap_bytes {
            self.stats.images_capped += 1;
            return Ok(());
        }
        let len = (f.stride as usize * f.height as usize).min(f.pixels.len());
        let image = fg::RawImage {
            timestamp: Some(self.timestamp(f.header.capture_ns)),
            frame_id: "camera".into(),
            width: f.width,
            height: f.height,
            encoding: "rgb8".into(),
            step: f.stride,
            data: foxglove::bytes::Bytes::copy_from_slice(&f.pixels[..len]),
        };
        self.write_protobuf(
            self.channels.image,
            "/camera/image",
            f.header.capture_ns,
            &image,
        )?;
        self.stats.images += 1;
        Ok(())
    }

    fn grid(&self, header: &Header, values: &[f32; GRID_CELLS]) -> fg::Grid {
        let mut data = Vec::with_capacity(GRID_CELLS * 4);
        for v in values {
            data.extend_from_slice(&v.to_le_bytes());
        }
        let cell = self.opts.grid_cell_m;
        fg::Grid {
            timestamp: Some(self.timestamp(header.capture_ns)),
            frame_id: "uav".into(),
            pose: Some(fg::Pose {
                position: Some(fg::Vector3 {
                    x: -(GRID as f64) * cell / 2.0,
                    y: -(GRID as f64) * cell / 2.0,
                    z: 0.0,
                }),
                orientation: Some(fg::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                }),
            }),
            column_count: GRID as u32,
            cell_size: Some(fg::Vector2 { x: cell, y: cell }),
            row_stride: (GRID * 4) as u32,
            cell_stride: 4,
            fields: vec![fg::PackedElementField {
                name: "similarity".into(),
                offset: 0,
                r#type: fg::packed_element_field::NumericType::Float32 as i32,
            }],
            data: foxglove::bytes::Bytes::from(data),
        }
    }

    /// A 15 x 15 map on `channel`, stamped when it was sent.
    fn write_map(
        &mut self,
        channel: u16,
        topic: &'static str,
        header: &Header,
        values: &[f32; GRID_CELLS],
    ) -> Result<(), RecordError> {
        self.note_sequence(channel, header);
        let g = self.grid(header, values);
        self.write_protobuf(channel, topic, send_time(header), &g)
    }

    /// Perception's S_t^raw.
    pub fn similarity(&mut self, m: &SimilarityMap) -> Result<(), RecordError> {
        let channel = self.channels.similarity;
        self.write_map(channel, "/perception/similarity", &m.header, &m.values)
    }

    /// The memory's fused map S_t.
    pub fn fused(&mut self, f: &FusedState) -> Result<(), RecordError> {
        let channel = self.channels.fused;
        self.write_map(channel, "/memory/fused", &f.header, &f.fused)
    }

    /// Cognition's decision: mode, anomaly, rule, AEM, rule action.
    pub fn decision(&mut self, d: &Decision) -> Result<(), RecordError> {
        self.note_sequence(self.channels.decision, &d.header);
        let v = serde_json::json!({
            "episode": d.header.episode,
            "frame": d.header.frame_id,
            "mode": if d.mode == shared_types::mode::NORMAL { "normal" } else { "anomaly" },
            "anomaly": match d.anomaly {
                shared_types::anomaly::PROLONGED_OCCLUSION => "prolonged occlusion",
                shared_types::anomaly::INTENSE_INTERFERENCE => "intense interference",
                _ => "none",
            },
            "rule": match d.rule {
                shared_types::rule::RULE_ONE => "rule 1",
                shared_types::rule::RULE_TWO => "rule 2",
                shared_types::rule::HOLD => "hold",
                _ => "none",
            },
            "aem": match d.aem {
                shared_types::aem::HANDLING => "handling",
                shared_types::aem::RECOVERED => "recovered",
                shared_types::aem::GAVE_UP => "gave up",
                _ => "idle",
            },
            "rule_action": d.rule_action,
        });
        self.write_json(self.channels.decision, send_time(&d.header), &v)
    }

    /// The action the policy published, and its latency breakdown from the trace stamps.
    pub fn action(&mut self, a: &Action) -> Result<(), RecordError> {
        self.note_sequence(self.channels.action, &a.header);
        let t = send_time(&a.header);
        let v = serde_json::json!({
            "episode": a.header.episode,
            "frame": a.header.frame_id,
            "action": a.action,
            "source": match a.source {
                shared_types::action_source::POLICY => "policy",
                shared_types::action_source::RULE_ONE => "rule 1",
                shared_types::action_source::RULE_TWO => "rule 2",
                _ => "hold",
            },
            "q_value": a.q_value,
        });
        self.write_json(self.channels.action, t, &v)?;
        let trace = &a.header.trace;
        let mut stages = serde_json::Map::new();
        for s in trace.stamps.iter().take(trace.len as usize) {
            let name = shared_types::StageId::from_u32(s.stage)
                .map_or_else(|| format!("stage {}", s.stage), |id| id.name().to_string());
            stages.insert(
                name,
                serde_json::json!(s.send_ns.saturating_sub(s.recv_ns) as f64 / 1e6),
            );
        }
        let latency = serde_json::json!({
            "episode": a.header.episode,
            "frame": a.header.frame_id,
            "e2e_ms": t.saturating_sub(a.header.capture_ns) as f64 / 1e6,
            "stages_ms": stages,
        });
        self.write_json(self.channels.latency, t, &latency)
    }

    /// Truth: the UAV's and the target's poses as transforms, and the episode's state.
    pub fn truth(&mut self, t: &Truth) -> Result<(), RecordError> {
        let ts = Some(self.timestamp(t.header.capture_ns));
        let yaw_quat = |yaw: f64| fg::Quaternion {
            x: 0.0,
            y: 0.0,
            z: (yaw / 2.0).sin(),
            w: (yaw / 2.0).cos(),
        };
        let uav = fg::FrameTransform {
            timestamp: ts,
            parent_frame_id: "world".into(),
            child_frame_id: "uav".into(),
            translation: Some(fg::Vector3 {
                x: t.uav.x as f64,
                y: t.uav.y as f64,
                z: t.uav.z as f64,
            }),
            rotation: Some(yaw_quat(t.uav.yaw as f64)),
        };
        let target = fg::FrameTransform {
            timestamp: ts,
            parent_frame_id: "world".into(),
            child_frame_id: "target".into(),
            translation: Some(fg::Vector3 {
                x: t.target_x as f64,
                y: t.target_y as f64,
                z: t.target_z as f64,
            }),
            rotation: Some(yaw_quat(t.target_heading as f64)),
        };
        self.write_protobuf(self.channels.tf, "/tf", t.header.capture_ns, &uav)?;
        self.write_protobuf(self.channels.tf, "/tf", t.header.capture_ns, &target)?;
        let v = serde_json::json!({
            "episode": t.header.episode,
            "frame": t.header.frame_id,
            "step": t.step,
            "status": shared_types::episode_status::name(t.episode_status),
            "tracking": t.tracking != 0,
            "visible_fraction": t.visible_fraction,
            "anomaly_truth": t.anomaly_truth,
            "reward": t.r_g + t.r_l + t.r_b,
        });
        self.write_json(self.channels.episode, t.header.capture_ns, &v)
    }

    /// The world's obstacles as a scene (cylinders on the ground).
    pub fn world(&mut self, w: &WorldMap) -> Result<(), RecordError> {
        let ts = Some(self.timestamp(w.header.capture_ns));
        let n = (w.n_obstacles as usize).min(w.obstacles.len());
        let cylinders = w.obstacles[..n]
            .iter()
            .map(|o| fg::CylinderPrimitive {
                pose: Some(fg::Pose {
                    position: Some(fg::Vector3 {
                        x: o.cx as f64,
                        y: o.cy as f64,
                        z: o.height as f64 / 2.0,
                    }),
                    orientation: Some(fg::Quaternion {
                        x: 0.0,
                        y: 0.0,
                        z: 0.0,
                        w: 1.0,
                    }),
                }),
                size: Some(fg::Vector3 {
                    x: 2.0 * o.radius as f64,
                    y: 2.0 * o.radius as f64,
                    z: o.height as f64,
                }),
                bottom_scale: 1.0,
                top_scale: 1.0,
                color: Some(if o.kind == shared_types::obstacle_kind::TREE {
                    fg::Color {
                        r: 0.2,
                        g: 0.6,
                        b: 0.2,
                        a: 0.6,
                    }
                } else {
                    fg::Color {
                        r: 0.6,
                        g: 0.5,
                        b: 0.45,
                        a: 0.8,
                    }
                }),
            })
            .collect();
        let scene = fg::SceneUpdate {
            deletions: Vec::new(),
            entities: vec![fg::SceneEntity {
                timestamp: ts,
                frame_id: "world".into(),
                id: format!("episode-{}", w.header.episode),
                cylinders,
                ..Default::default()
            }],
        };
        self.write_protobuf(self.channels.world, "/world", w.header.capture_ns, &scene)
    }

    /// A line on `/events` (level: 2 info, 3 warning, 4 error).
    pub fn event(
        &mut self,
        monotonic_ns: u64,
        level: i32,
        name: &str,
        message: &str,
    ) -> Result<(), RecordError> {
        let log = fg::Log {
            timestamp: Some(self.timestamp(monotonic_ns)),
            level,
            message: message.to_string(),
            name: name.to_string(),
            file: String::new(),
            line: 0,
        };
        self.write_protobuf(self.channels.events, "/events", monotonic_ns, &log)
    }

    /// One sample's bytes on `service`'s raw contract channel (`cel replay` reads them back).
    /// `bytes` is the whole `#[repr(C)]` message of type `type_name` (its versioned name).
    pub fn contract(
        &mut self,
        service: &'static str,
        type_name: &'static str,
        header: &Header,
        bytes: &[u8],
    ) -> Result<(), RecordError> {
        let channel = match self.channels.contract.get(service) {
            Some(&c) => c,
            None => {
                let c = self.add_contract_channel(service, type_name)?;
                self.channels.contract.insert(service, c);
                c
            }
        };
        self.note_sequence(channel, header);
        self.scratch.clear();
        self.scratch.extend_from_slice(bytes);
        self.write_raw(channel, send_time(header))
    }

    fn add_contract_channel(
        &mut self,
        service: &'static str,
        type_name: &'static str,
    ) -> Result<u16, RecordError> {
        // The schema: the message's field table and those of the types it is made of.
        let types = shared_types::contract::types();
        let rust_type = shared_types::contract::services()
            .into_iter()
            .find(|s| s.service == service)
            .map(|s| s.rust_type);
        let schema = serde_json::json!({
            "type": rust_type,
            "type_name": type_name,
            "byte_order": "little",
            "types": types,
        });
        let data = serde_json::to_vec(&schema).map_err(|e| RecordError::Encode {
            topic: "schema",
            detail: e.to_string(),
        })?;
        let schema = self
            .writer
            .add_schema(type_name, CONTRACT_ENCODING, &data)?;
        Ok(self.writer.add_channel(
            schema,
            &contract_topic(service),
            CONTRACT_ENCODING,
            &BTreeMap::new(),
        )?)
    }

    /// A file carried in the recording (a stage's configuration, the pipeline file).
    pub fn attach(&mut self, name: &str, media_type: &str, data: &[u8]) -> Result<(), RecordError> {
        let t = self.time_of(shared_types::monotonic_ns());
        self.writer.attach(&mcap::Attachment {
            log_time: t,
            create_time: t,
            name: name.to_string(),
            media_type: media_type.to_string(),
            data: std::borrow::Cow::Borrowed(data),
        })?;
        Ok(())
    }

    /// Ends the current chunk and writes it out: everything so far survives a crash.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        Ok(self.writer.flush()?)
    }

    /// Writes the summary and the footer.
    pub fn finish(mut self) -> Result<RecordStats, RecordError> {
        self.writer.finish()?;
        Ok(self.stats)
    }
}

/// When the message was sent: its last trace stamp, else its capture time.
fn send_time(h: &Header) -> u64 {
    let n = (h.trace.len as usize).min(h.trace.stamps.len());
    n.checked_sub(1)
        .map(|i| h.trace.stamps[i].send_ns)
        .filter(|&t| t > 0)
        .unwrap_or(h.capture_ns)
}

fn wall_minus_monotonic_ns() -> i128 {
    let wall = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i128);
    wall - shared_types::monotonic_ns() as i128
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::Message;

    fn topics(bytes: &[u8]) -> BTreeMap<String, usize> {
        let mut counts = BTreeMap::new();
        for m in mcap::MessageStream::new(bytes).expect("an MCAP file") {
            let m = m.expect("a whole message");
            *counts.entry(m.channel.topic.clone()).or_insert(0) += 1;
        }
        counts
    }

    #[test]
    fn every_nth_frame_is_written_and_gaps_in_frame_ids_count_as_missed() {
        let mut rec = Recorder::new(
            std::io::Cursor::new(Vec::new()),
            RecordOptions {
                every_nth_frame: 3,
                ..RecordOptions::default()
            },
        )
        .expect("recorder");
        let mut frame = Frame::boxed_zeroed();
        (frame.width, frame.height, frame.stride) = (4, 2, 12);
        let mut map = SimilarityMap::zeroed();
        for id in (0..10).filter(|&i| i != 5) {
            frame.header.frame_id = id;
            map.header.frame_id = id;
            rec.frame(&frame).expect("frame");
            rec.similarity(&map).expect("map");
        }
        rec.event(0, 2, "memory", "ready").expect("event");
        let stats = rec.stats;
        assert_eq!(stats.images, 4, "frames 0, 3, 6, 9");
        assert_eq!(stats.images_skipped, 5);
        assert_eq!(stats.dropped, 2, "frame 5 missing on both channels");
    }

    #[test]
    fn a_finished_recording_reads_back_with_the_mcap_crate() {
        let buf = std::io::Cursor::new(Vec::new());
        let mut rec = Recorder::new(buf, RecordOptions::default()).expect("recorder");
        let mut d = Decision::zeroed();
        let mut t = Truth::zeroed();
        for id in 0..5 {
            d.header.frame_id = id;
            t.header.frame_id = id;
            rec.decision(&d).expect("decision");
            rec.truth(&t).expect("truth");
        }
        let Recorder {
            mut writer, stats, ..
        } = rec;
        writer.finish().expect("finish");
        let out = writer.into_inner();
        assert_eq!(
            stats.messages,
            5 * 4,
            "a decision, two transforms, an episode state"
        );
        let t = topics(out.get_ref());
        assert_eq!(t.get("/cognition/decision"), Some(&5));
        assert_eq!(t.get("/tf"), Some(&10));
        assert_eq!(t.get("/truth/episode"), Some(&5));
    }
}
