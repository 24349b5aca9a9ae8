//! The contract as data: every message type field by field (name, type, offset, size), its
//! versioned type name, size and alignment, and every service with its type and QoS. `cel
//! contract --markdown` prints it as docs/stages.md holds it (a test keeps the two equal) and
//! `cel contract --json` gives the same for tools. A test checks that each type's fields tile
//! it up to alignment padding (no field left out), so the lists below cannot drift from the
//! structs silently.

use crate::constants::*;
use crate::geometry::ActionSteps;
use crate::header::{Header, Trace, TraceStamp};
use crate::messages::*;
use crate::services::{Message, Qos};

/// One field of a contract type.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FieldInfo {
    pub name: &'static str,
    /// The Rust type as written (`[f32; GRID_CELLS]`, `Header`, `u32`).
    pub ty: &'static str,
    pub offset: usize,
    pub size: usize,
}

/// A `#[repr(C)]` type of the contract.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TypeInfo {
    pub name: &'static str,
    pub size: usize,
    pub align: usize,
    pub fields: Vec<FieldInfo>,
}

/// A service: its name below `cel/<domain>/`, its message type and QoS.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ServiceInfo {
    pub service: &'static str,
    pub rust_type: &'static str,
    /// The versioned type name iceoryx2 compares (`cel::Frame/v1`).
    pub type_name: &'static str,
    pub size: usize,
    pub align: usize,
    pub subscriber_max_buffer: usize,
    pub subscriber_buffer: usize,
    pub history: usize,
    pub max_subscribers: usize,
    pub max_publishers: usize,
    pub max_nodes: usize,
    pub max_borrowed: usize,
    /// The runtime zero-fills a loaned sample before the stage writes it.
    pub zero_on_loan: bool,
}

macro_rules! type_info {
    ($t:ident { $($f:ident : $ft:ty),* $(,)? }) => {
        TypeInfo {
            name: stringify!($t),
            size: core::mem::size_of::<$t>(),
            align: core::mem::align_of::<$t>(),
            fields: vec![$(FieldInfo {
                name: stringify!($f),
                ty: stringify!($ft),
                offset: core::mem::offset_of!($t, $f),
                size: core::mem::size_of::<$ft>(),
            }),*],
        }
    };
}

/// Every `#[repr(C)]` type the messages are made of, the messages included.
pub fn types() -> Vec<TypeInfo> {
    vec![
        type_info!(TraceStamp {
            stage: u32,
            _reserved: u32,
            recv_ns: u64,
            send_ns: u64
        }),
        type_info!(Trace {
            len: u32,
            overflowed: u32,
            stamps: [TraceStamp; MAX_TRACE]
        }),
        type_info!(Header {
            run_id: u64,
            episode: u32,
            flags: u32,
            frame_id: u64,
            capture_ns: u64,
            trace: Trace
        }),
        type_info!(UavPose {
            x: f32,
            y: f32,
            z: f32,
            yaw: f32
        }),
        type_info!(CameraIntrinsics {
            fx: f32,
            fy: f32,
            cx: f32,
            cy: f32,
            pitch: f32,
            _reserved: f32
        }),
        type_info!(Frame {
            header: Header,
            width: u32,
            height: u32,
            stride: u32,
            encoding: u32,
            pose: UavPose,
            camera: CameraIntrinsics,
            pixels: [u8; MAX_FRAME_BYTES]
        }),
        type_info!(TemplateImage {
            width: u32,
            height: u32,
            scale: f32,
            view_yaw: f32,
            pixels: [u8; MAX_TEMPLATE_BYTES]
        }),
        type_info!(Templates {
            header: Header,
            count: u32,
            generation: u32,
            images: [TemplateImage; MAX_TEMPLATES]
        }),
        type_info!(SimilarityMap {
            header: Header,
            pose: UavPose,
            camera: CameraIntrinsics,
            values: [f32; GRID_CELLS],
            best_template: [u8; GRID_CELLS],
            _pad: [u8; 3],
            guarded_features: u32,
            _reserved: u32
        }),
        type_info!(Peak {
            value: f32,
            x: f32,
            y: f32
        }),
        type_info!(PeakSet {
            n: u32,
            peaks: [Peak; MAX_PEAKS]
        }),
        type_info!(TrackedPeak {
            id: u32,
            age: u32,
            world_x: f32,
            world_y: f32,
            cumulative: f32,
            dominance: f32
        }),
        type_info!(Landmark {
            valid: u32,
            confidence: f32,
            x: f32,
            y: f32,
            uav: UavPose,
            frame_id: u64
        }),
        type_info!(FusedState {
            header: Header,
            pose: UavPose,
            camera: CameraIntrinsics,
            raw: [f32; GRID_CELLS],
            fused: [f32; GRID_CELLS],
            peaks: PeakSet,
            history_len: u32,
            passthrough: u32,
            history_maps: [[f32; GRID_CELLS]; HISTORY],
            history_poses: [UavPose; HISTORY],
            history_peaks: [PeakSet; HISTORY],
            n_tracked: u32,
            history_restarted: u32,
            tracked: [TrackedPeak; MAX_PEAKS],
            landmark: Landmark
        }),
        type_info!(CofTerms {
            j_n: f32,
            j_ocl: f32,
            j_int: f32,
            c_res: f32,
            c_t: f32,
            c_e: f32,
            recovery_reward: f32,
            _reserved: f32
        }),
        type_info!(Decision {
            header: Header,
            pose: UavPose,
            mode: u8,
            anomaly: u8,
            rule: u8,
            aem: u8,
            rule_action: u8,
            _pad: [u8; 3],
            cof: CofTerms,
            policy_state_len: u32,
            _pad2: u32,
            policy_state: [f32; POLICY_STATE_DIM]
        }),
        type_info!(Action {
            header: Header,
            action: u8,
            source: u8,
            _pad: [u8; 2],
            q_value: f32
        }),
        type_info!(ActionOutcome {
            frame_id: u64,
            received_ns: u64,
            capture_ns: u64,
            outcome: u8,
            action: u8,
            source: u8,
            _pad: [u8; 5],
            trace: Trace
        }),
        type_info!(Truth {
            header: Header,
            uav: UavPose,
            target_x: f32,
            target_y: f32,
            target_z: f32,
            target_heading: f32,
            visible_fraction: f32,
            in_image: u32,
            image_u: f32,
            image_v: f32,
            block_x: i32,
            block_y: i32,
            occluder_id: i32,
            distractors_in_view: u32,
            r_g: f32,
            r_l: f32,
            r_b: f32,
            episode_status: u32,
            step: u32,
            path_length: f32,
            straight_line: f32,
            anomaly_truth: u32,
            deadline_misses: u32,
            rejected_actions: u32,
            last_action: ActionOutcome,
            reference_action: u32,
            tracking: u32
        }),
        type_info!(Obstacle {
            id: u32,
            kind: u32,
            cx: f32,
            cy: f32,
            radius: f32,
            height: f32
        }),
        type_info!(Bounds {
            x_min: f32,
            x_max: f32,
            y_min: f32,
            y_max: f32,
            z_min: f32,
            z_max: f32
        }),
        type_info!(WorldMap {
            header: Header,
            bounds: Bounds,
            steps: ActionSteps,
            frame_rate_hz: f32,
            n_obstacles: u32,
            _pad: u32,
            obstacles: [Obstacle; MAX_OBSTACLES]
        }),
        type_info!(Heartbeat {
            header: Header,
            stage: u32,
            pid: u32,
            seq: u64,
            time_ns: u64,
            state: u32,
            _pad: u32,
            processed: u64,
            skipped: u64,
            errors: u64,
            last_frame_id: u64
        }),
        type_info!(Control {
            header: Header,
            command: u32,
            time_mode: u32,
            seed: u64,
            max_steps: u32,
            lockstep_timeout_ms: u32
        }),
        type_info!(ActionSteps {
            horizontal_m: f32,
            vertical_m: f32,
            yaw_deg: f32
        }),
    ]
}

fn service<M: Message>(rust_type: &'static str) -> ServiceInfo {
    let q: Qos = M::QOS;
    ServiceInfo {
        service: M::SERVICE,
        rust_type,
        type_name: M::contract_type_name(),
        size: core::mem::size_of::<M>(),
        align: core::mem::align_of::<M>(),
        subscriber_max_buffer: q.subscriber_max_buffer,
        subscriber_buffer: q.subscriber_buffer,
        history: q.history,
        max_subscribers: q.max_subscribers,
        max_publishers: q.max_publishers,
        max_nodes: q.max_nodes,
        max_borrowed: q.max_borrowed,
        zero_on_loan: M::ZERO_ON_LOAN,
    }
}

/// Every service of a pipeline, in the order of `ALL_SERVICES`.
pub fn services() -> Vec<ServiceInfo> {
    vec![
        service::<Frame>("Frame"),
        service::<Templates>("Templates"),
        service::<SimilarityMap>("SimilarityMap"),
        service::<FusedState>("FusedState"),
        service::<Decision>("Decision"),
        service::<Action>("Action"),
        service::<Truth>("Truth"),
        service::<WorldMap>("WorldMap"),
        service::<Heartbeat>("Heartbeat"),
        service::<Control>("Control"),
    ]
}

/// The contract as markdown: the services, then every type field by field.
pub fn markdown() -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "## Services\n\nEach lives at `cel/<domain>/<service>` (a publish-subscribe service and an event service of the same name for wake-ups).\n\n| service | message | type name | size (B) | align | subscriber buffer (max) | history | subscribers | publishers | nodes | borrowed |\n|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"
    );
    for s in services() {
        let _ = writeln!(
            out,
            "| {} | `{}` | `{}` | {} | {} | {} ({}) | {} | {} | {} | {} | {} |",
            s.service,
            s.rust_type,
            s.type_name,
            s.size,
            s.align,
            s.subscriber_buffer,
            s.subscriber_max_buffer,
            s.history,
            s.max_subscribers,
            s.max_publishers,
            s.max_nodes,
            s.max_borrowed
        );
    }
    let _ = writeln!(out, "\n## Types\n\nLittle endian, `#[repr(C)]`; offsets and sizes in bytes. Fields named `_pad` or `_reserved`, and padding, are zero (the runtime zero-fills loaned samples of every service but `frame` and `templates`, whose writers set every byte they send).");
    for t in types() {
        let _ = writeln!(
            out,
            "\n### `{}` ({} bytes, align {})\n\n| field | type | offset | size |\n|---|---|---:|---:|",
            t.name, t.size, t.align
        );
        let mut at = 0;
        for f in &t.fields {
            if f.offset > at {
                let _ = writeln!(out, "| (padding) | | {at} | {} |", f.offset - at);
            }
            let _ = writeln!(
                out,
                "| `{}` | `{}` | {} | {} |",
                f.name, f.ty, f.offset, f.size
            );
            at = f.offset + f.size;
        }
        if t.size > at {
            let _ = writeln!(out, "| (padding) | | {at} | {} |", t.size - at);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_types_fields_tile_it_up_to_alignment_padding() {
        for t in types() {
            let mut at = 0;
            for f in &t.fields {
                assert!(
                    f.offset >= at && f.offset - at < 8,
                    "{}.{}: at {} after {at}: a field is missing before it",
                    t.name,
                    f.name,
                    f.offset
                );
                at = f.offset + f.size;
            }
            assert!(
                at <= t.size && t.size - at < t.align,
                "{}: fields end at {at} of {} bytes",
                t.name,
                t.size
            );
        }
    }

    #[test]
    fn every_message_begins_with_its_header() {
        for s in services() {
            let t = types()
                .into_iter()
                .find(|t| t.name == s.rust_type)
                .expect("the service's type");
            let first = t.fields.first().expect("a field");
            assert_eq!(
                (first.name, first.ty, first.offset),
                ("header", "Header", 0),
                "{}",
                t.name
            );
        }
    }

    #[test]
    fn every_service_of_the_pipeline_is_described_once() {
        let names: Vec<&str> = services().iter().map(|s| s.service).collect();
        assert_eq!(names, crate::services::ALL_SERVICES.to_vec());
        for s in services() {
            assert!(
                types().iter().any(|t| t.name == s.rust_type),
                "{}",
                s.rust_type
            );
        }
    }
}
