//! The triangles the camera draws: the static world's (buildings and trees, built once per
//! episode, each object with a bounding sphere for view culling) and the agents' bodies
//! (rebuilt every frame).

use crate::agents::{Vehicle, Walker};
use crate::render::{push_box, push_disc, push_ellipsoid, Pattern, Tri};
use crate::scenario::ShirtPattern;
use crate::world::World;
use shared_types::geometry::camera_axes;
use shared_types::{CameraIntrinsics, UavPose};

/// A static object's triangles (`start..end` of the static triangles) with a bounding sphere
/// for view culling.
pub(crate) struct Object {
    centre: [f32; 3],
    radius: f32,
    pub(crate) start: usize,
    pub(crate) end: usize,
}

/// The static world's triangles, and its objects: the buildings in order (walls, then the
/// roof's two triangles last), then the trees (the trunk's box, then the canopy).
pub(crate) fn build_static(world: &World) -> (Vec<Tri>, Vec<Object>) {
    let mut static_tris = Vec::new();
    let mut objects = Vec::new();
    for b in &world.buildings {
        let start = static_tris.len();
        push_box(
            &mut static_tris,
            [b.cx, b.cy, b.height / 2.0],
            [b.hx, b.hy, b.height / 2.0],
            0.0,
            b.wall,
            Pattern::Windows,
        );
        // Roofs are drawn flat in their own colour: replace the top quad's colour.
        let top = static_tris.len() - 2;
        for t in &mut static_tris[top..] {
            t.colour = b.roof;
            t.pattern = Pattern::Flat;
        }
        objects.push(Object {
            centre: [b.cx, b.cy, b.height / 2.0],
            radius: (b.hx * b.hx + b.hy * b.hy + b.height * b.height / 4.0).sqrt(),
            start,
            end: static_tris.len(),
        });
    }
    for t in &world.trees {
        let start = static_tris.len();
        push_box(
            &mut static_tris,
            [t.x, t.y, t.canopy_z / 2.0],
            [0.15, 0.15, t.canopy_z / 2.0],
            0.0,
            [90, 65, 40],
            Pattern::Flat,
        );
        push_ellipsoid(
            &mut static_tris,
            [t.x, t.y, t.canopy_z],
            [t.canopy_r, t.canopy_r, t.canopy_r],
            t.colour,
            t.id,
        );
        objects.push(Object {
            centre: [t.x, t.y, t.canopy_z / 2.0 + t.canopy_r / 2.0],
            radius: t.canopy_z / 2.0 + t.canopy_r * 1.5,
            start,
            end: static_tris.len(),
        });
    }
    (static_tris, objects)
}

/// Replaces `visible` with the triangles of the objects whose bounding sphere reaches into the
/// view of a `w` x `h` camera at `uav`.
pub(crate) fn cull_static(
    objects: &[Object],
    static_tris: &[Tri],
    uav: &UavPose,
    camera: &CameraIntrinsics,
    (w, h): (f32, f32),
    visible: &mut Vec<Tri>,
) {
    let (f, r, d) = camera_axes(uav, camera);
    let tx = (w / 2.0) / camera.fx;
    let ty = (h / 2.0) / camera.fy;
    visible.clear();
    for o in objects {
        let q = [
            o.centre[0] - uav.x,
            o.centre[1] - uav.y,
            o.centre[2] - uav.z,
        ];
        let z = f[0] * q[0] + f[1] * q[1] + f[2] * q[2];
        let x = r[0] * q[0] + r[1] * q[1] + r[2] * q[2];
        let y = d[0] * q[0] + d[1] * q[1] + d[2] * q[2];
        if z + o.radius < 0.05 {
            continue;
        }
        // Side planes of the frustum (normalised by the plane's slope).
        let kx = (1.0 + tx * tx).sqrt();
        let ky = (1.0 + ty * ty).sqrt();
        if (x.abs() - tx * z) / kx > o.radius || (y.abs() - ty * z) / ky > o.radius {
            continue;
        }
        visible.extend_from_slice(&static_tris[o.start..o.end]);
    }
}

/// A walker's body: legs, shirt, head (one box each), then its umbrella if it carries one.
pub(crate) fn push_walker(out: &mut Vec<Tri>, w: &Walker) {
    let shirt_pattern = match w.pattern {
        ShirtPattern::Plain => Pattern::Flat,
        ShirtPattern::Stripes => Pattern::Stripes {
            period: 0.12,
            alt: w.alt,
        },
        ShirtPattern::Checks => Pattern::Checks {
            period: 0.12,
            alt: w.alt,
        },
    };
    // (centre height, half extents, colour, pattern) of the legs, the shirt and the head.
    let parts = [
        (0.42, [0.12, 0.2, 0.42], [45, 45, 60], Pattern::Flat),
        (1.15, [0.14, 0.25, 0.32], w.shirt, shirt_pattern),
        (1.6, [0.11, 0.11, 0.12], [225, 185, 150], Pattern::Flat),
    ];
    for (z, half, colour, pattern) in parts {
        push_box(out, [w.x, w.y, z], half, w.heading, colour, pattern);
    }
    if w.umbrella {
        push_disc(out, [w.x, w.y, 2.1], 0.75, [30, 30, 120], [200, 200, 40]);
    }
}

/// A vehicle's body: one box.
pub(crate) fn push_vehicle(out: &mut Vec<Tri>, v: &Vehicle) {
    push_box(
        out,
        [v.x, v.y, 0.75],
        [2.2, 0.9, 0.75],
        v.heading,
        v.colour,
        Pattern::Flat,
    );
}

/// Replaces `out` with the agents' bodies: the target, the distractors, the vehicles.
pub(crate) fn build_dynamic(
    out: &mut Vec<Tri>,
    target: &Walker,
    distractors: &[Walker],
    vehicles: &[Vehicle],
) {
    out.clear();
    push_walker(out, target);
    for d in distractors {
        push_walker(out, d);
    }
    for v in vehicles {
        push_vehicle(out, v);
    }
}
