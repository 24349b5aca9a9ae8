//! The truth of a frame: how much of the target the UAV sees (ray casts from the camera to
//! sample points of its body through the world's colliders and the target's umbrella), where
//! it is in the image, whether the UAV is tracking it, the rewards and the anomaly of the frame.

use crate::agents::Walker;
use crate::scenario::Scenario;
use crate::world::World;
use rapier3d::prelude::*;
use shared_types::geometry::world_to_pixel;
use shared_types::{anomaly, CameraIntrinsics, UavPose};

/// Truth of the current frame.
#[derive(Debug, Clone, Copy, Default)]
pub struct FrameTruth {
    pub target: [f32; 3],
    pub target_heading: f32,
    pub visible_fraction: f32,
    pub in_image: bool,
    pub image_uv: (f32, f32),
    pub block: Option<(usize, usize)>,
    pub occluder_id: i32,
    pub distractors_in_view: u32,
    pub tracking: bool,
    pub r_g: f32,
    pub r_l: f32,
    pub r_b: f32,
    pub anomaly: u8,
}

/// Body sample points of a walker for line-of-sight checks (relative: forward, left, up).
const BODY_POINTS: [[f32; 3]; 9] = [
    [0.0, 0.0, 1.62],
    [0.0, 0.18, 1.35],
    [0.0, -0.18, 1.35],
    [0.0, 0.18, 0.95],
    [0.0, -0.18, 0.95],
    [0.0, 0.0, 1.15],
    [0.0, 0.1, 0.4],
    [0.0, -0.1, 0.4],
    [0.0, 0.0, 0.1],
];

/// Whether `p` is in the line of sight of the UAV at `uav`, and if not, the id of what hides
/// it (a collider's `user_data`; 0 for the target's umbrella; -1 when unknown).
fn point_visible(world: &World, uav: &UavPose, target: &Walker, p: [f32; 3]) -> (bool, i32) {
    let o = [uav.x, uav.y, uav.z];
    let dir = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
    let len = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
    if len < 1e-3 {
        return (true, -1);
    }
    let ray = Ray::new(
        Vector::new(o[0], o[1], o[2]),
        Vector::new(dir[0] / len, dir[1] / len, dir[2] / len),
    );
    if let Some((handle, _toi)) =
        world
            .physics
            .cast_ray(&ray, len - 0.05, true, QueryFilter::default())
    {
        let id = world
            .physics
            .colliders
            .get(handle)
            .map(|c| c.user_data as i32)
            .unwrap_or(-1);
        return (false, id);
    }
    // The umbrella: a disc of radius 0.75 m at 2.1 m over the target.
    if target.umbrella && p[2] < 2.0 {
        let t = (2.1 - o[2]) / (dir[2] / len);
        if t > 0.0 && t < len {
            let (ux, uy) = (o[0] + t * dir[0] / len, o[1] + t * dir[1] / len);
            if (ux - target.x).powi(2) + (uy - target.y).powi(2) < 0.75 * 0.75 {
                return (false, 0);
            }
        }
    }
    (true, -1)
}

/// The truth of the frame the UAV at `uav` sees with `camera`: how much of the target is
/// visible (ray casts to its body points), where it is in the image, whether the UAV is
/// tracking it, the rewards and the anomaly of the frame (docs/scenarios.md).
pub(crate) fn compute_truth(
    scenario: &Scenario,
    world: &World,
    uav: &UavPose,
    camera: &CameraIntrinsics,
    target: &Walker,
    distractors: &[Walker],
) -> FrameTruth {
    let (w, h) = (
        scenario.uav.image_width as f32,
        scenario.uav.image_height as f32,
    );
    let t = target;
    let (s, c) = t.heading.sin_cos();
    let mut visible = 0;
    let mut occluder = -1;
    for bp in BODY_POINTS {
        let p = [
            t.x + bp[0] * c - bp[1] * s,
            t.y + bp[0] * s + bp[1] * c,
            bp[2],
        ];
        let in_view = world_to_pixel(uav, camera, p)
            .is_some_and(|(u, v)| u >= 0.0 && v >= 0.0 && u < w && v < h);
        if !in_view {
            continue;
        }
        let (ok, id) = point_visible(world, uav, target, p);
        if ok {
            visible += 1;
        } else if occluder < 0 {
            occluder = id;
        }
    }
    let visible_fraction = visible as f32 / BODY_POINTS.len() as f32;
    let centre = [t.x, t.y, 1.1];
    let uv = world_to_pixel(uav, camera, centre);
    let in_image = uv.is_some_and(|(u, v)| u >= 0.0 && v >= 0.0 && u < w && v < h);
    let (u, v) = uv.unwrap_or((-1.0, -1.0));
    let block = if in_image {
        shared_types::geometry::pixel_to_block(u, v, w as u32, h as u32)
    } else {
        None
    };
    let rules = &scenario.episode;
    let near_centre = in_image
        && (u - w / 2.0).abs() < rules.centre_fraction * w
        && (v - h / 2.0).abs() < rules.centre_fraction * h;
    let tracking = visible_fraction >= rules.visible_threshold && near_centre;
    let distractors_in_view = distractors
        .iter()
        .filter(|d| {
            world_to_pixel(uav, camera, [d.x, d.y, 1.1])
                .is_some_and(|(u, v)| u >= 0.0 && v >= 0.0 && u < w && v < h)
        })
        .count() as u32;
    // Rewards (docs/scenarios.md): tracking quality, loss penalty, boundary penalty.
    let r_g = if visible_fraction >= rules.visible_threshold && in_image {
        let du = (u - w / 2.0) / (w / 2.0);
        let dv = (v - h / 2.0) / (h / 2.0);
        (1.0 - (du * du + dv * dv).sqrt() / std::f32::consts::SQRT_2).max(0.0)
    } else {
        0.0
    };
    let r_l = if tracking { 0.0 } else { -1.0 };
    let b = &world.bounds;
    let edge = (uav.x - b.x_min)
        .min(b.x_max - uav.x)
        .min(uav.y - b.y_min)
        .min(b.y_max - uav.y);
    let r_b = if edge < 0.0 {
        -10.0
    } else if edge < rules.boundary_margin_m {
        -(1.0 - edge / rules.boundary_margin_m.max(1e-3))
    } else {
        0.0
    };
    let occluded = in_image && visible_fraction < rules.visible_threshold && occluder >= 0;
    let confusable = distractors.iter().any(|d| {
        d.level >= 0.9
            && (d.x - t.x).powi(2) + (d.y - t.y).powi(2) < 36.0
            && world_to_pixel(uav, camera, [d.x, d.y, 1.1])
                .is_some_and(|(u, v)| u >= 0.0 && v >= 0.0 && u < w && v < h)
    });
    let anomaly = if occluded {
        anomaly::PROLONGED_OCCLUSION
    } else if confusable {
        anomaly::INTENSE_INTERFERENCE
    } else {
        anomaly::NONE
    };
    FrameTruth {
        target: [t.x, t.y, 0.0],
        target_heading: t.heading,
        visible_fraction,
        in_image,
        image_uv: (u, v),
        block,
        occluder_id: occluder,
        distractors_in_view,
        tracking,
        r_g,
        r_l,
        r_b,
        anomaly,
    }
}

/// Whether the target's start is in view, near the image centre, with a clear line of sight
/// to its torso from `uav`.
pub(crate) fn start_view_is_clear(
    world: &World,
    uav: &UavPose,
    cam: &CameraIntrinsics,
    s: &Scenario,
    p0: [f32; 2],
) -> bool {
    let (w, h) = (s.uav.image_width as f32, s.uav.image_height as f32);
    let torso = [p0[0], p0[1], 1.2];
    let Some((u, v)) = world_to_pixel(uav, cam, torso) else {
        return false;
    };
    if (u - w / 2.0).abs() > 0.25 * w || (v - h / 2.0).abs() > 0.25 * h {
        return false;
    }
    let o = [uav.x, uav.y, uav.z];
    let d = [torso[0] - o[0], torso[1] - o[1], torso[2] - o[2]];
    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let ray = Ray::new(
        Vector::new(o[0], o[1], o[2]),
        Vector::new(d[0] / len, d[1] / len, d[2] / len),
    );
    world
        .physics
        .cast_ray(&ray, len - 0.05, true, QueryFilter::default())
        .is_none()
}
