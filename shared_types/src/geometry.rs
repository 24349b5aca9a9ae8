//! The geometry every stage shares: world and camera conventions, projections between image,
//! grid and ground, and the kinematics of the 12 actions. Keeping it here means the simulator
//! that renders, the memory that projects history and the rules that plan all agree.
//!
//! Conventions (see docs/contract.md):
//! - World: x east, y north, z up, metres; the ground is the plane z = 0.
//! - UAV yaw: heading angle from +x, counter-clockwise, radians.
//! - Camera: at the UAV's position, optical axis along the heading, pitched down by
//!   `CameraIntrinsics::pitch` radians below the horizon. Image u to the right, v down,
//!   pinhole (fx, fy, cx, cy) in pixels.
//! - Grid: the image is cut into GRID x GRID blocks; block (col, row) covers
//!   u in [col, col+1) * w / GRID and v in [row, row+1) * h / GRID. Peak positions are in
//!   block units with block centres at col + 0.5, row + 0.5.

use crate::constants::GRID;
use crate::constants::{FlightAction, NUM_ACTIONS};
use crate::messages::{CameraIntrinsics, UavPose};
use iceoryx2::prelude::ZeroCopySend;
use nalgebra::{Point2, Point3, Rotation2, Rotation3, Vector2, Vector3};

/// The UAV's position as a world point.
pub fn position(pose: &UavPose) -> Point3<f32> {
    Point3::new(pose.x, pose.y, pose.z)
}

/// The UAV's heading as a rotation of the ground plane: body (forward, left) to world (x, y).
pub fn heading(pose: &UavPose) -> Rotation2<f32> {
    Rotation2::new(pose.yaw)
}

/// The pinhole camera of one UAV pose: where it is, how it is turned and its intrinsics. The
/// simulator's renderer, the memory's projections between views and the stages' image-ground
/// look-ups all go through it, so they agree to the bit.
///
/// The rotation is kept as a matrix (its columns are the camera's axes), not a quaternion:
/// world-to-camera is then the three dot products of the axes with the offset, in the order
/// the stages have always computed them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Camera to world: the columns are the camera's right (image +u), down (image +v) and
    /// forward (optical axis) in world coordinates.
    pub rotation: Rotation3<f32>,
    /// The optical centre, at the UAV's position.
    pub centre: Point3<f32>,
    pub intrinsics: CameraIntrinsics,
}

impl Default for Camera {
    /// The camera of the default pose and intrinsics (at the origin, looking along +x).
    fn default() -> Self {
        Camera::new(&UavPose::default(), &CameraIntrinsics::default())
    }
}

impl Camera {
    /// The camera at `pose` (heading `pose.yaw`), pitched down by `cam.pitch`.
    pub fn new(pose: &UavPose, cam: &CameraIntrinsics) -> Camera {
        let (sy, cy) = pose.yaw.sin_cos();
        let (sp, cp) = cam.pitch.sin_cos();
        let forward = Vector3::new(cy * cp, sy * cp, -sp);
        let right = Vector3::new(sy, -cy, 0.0);
        // down = forward x right: +v points to the ground ahead of the image centre.
        let down = forward.cross(&right);
        Camera {
            rotation: Rotation3::from_basis_unchecked(&[right, down, forward]),
            centre: position(pose),
            intrinsics: *cam,
        }
    }

    fn axis(&self, i: usize) -> Vector3<f32> {
        self.rotation.matrix().column(i).into_owned()
    }

    /// The optical axis in world coordinates (unit length).
    pub fn forward(&self) -> Vector3<f32> {
        self.axis(2)
    }

    /// Image +u in world coordinates (unit length, horizontal).
    pub fn right(&self) -> Vector3<f32> {
        self.axis(0)
    }

    /// Image +v in world coordinates (unit length).
    pub fn down(&self) -> Vector3<f32> {
        self.axis(1)
    }

    /// Normalised image coordinates ((u - cx) / fx, (v - cy) / fy) of pixel (u, v).
    pub fn normalised(&self, u: f32, v: f32) -> Vector2<f32> {
        let c = &self.intrinsics;
        Vector2::new((u - c.cx) / c.fx, (v - c.cy) / c.fy)
    }

    /// World direction (not unit length) through normalised image coordinates `n`:
    /// forward + n.x right + n.y down.
    pub fn direction(&self, n: Vector2<f32>) -> Vector3<f32> {
        self.forward() + self.right() * n.x + self.down() * n.y
    }

    /// Unit world direction of the ray through pixel (u, v).
    pub fn pixel_ray(&self, u: f32, v: f32) -> Vector3<f32> {
        self.direction(self.normalised(u, v)).normalize()
    }

    /// Where the ray through pixel (u, v) meets the ground plane z = `ground_z`, if it points
    /// down.
    pub fn pixel_to_ground(&self, u: f32, v: f32, ground_z: f32) -> Option<Point3<f32>> {
        let d = self.pixel_ray(u, v);
        if d.z >= -1e-6 {
            return None;
        }
        let t = (ground_z - self.centre.z) / d.z;
        if t <= 0.0 {
            return None;
        }
        Some(self.centre + d * t)
    }

    /// Camera coordinates (right, down, forward depth) of world point `p`.
    pub fn world_to_camera(&self, p: &Point3<f32>) -> Vector3<f32> {
        self.rotation.inverse_transform_vector(&(p - self.centre))
    }

    /// Pixel of camera-frame point `c` (any depth; the caller checks it is in front).
    pub fn camera_to_pixel(&self, c: &Vector3<f32>) -> Point2<f32> {
        let k = &self.intrinsics;
        Point2::new(k.cx + k.fx * c.x / c.z, k.cy + k.fy * c.y / c.z)
    }

    /// Pixel of world point `p`, if it is in front of the camera (not checked against the
    /// image size).
    pub fn world_to_pixel(&self, p: &Point3<f32>) -> Option<Point2<f32>> {
        let c = self.world_to_camera(p);
        (c.z > 1e-3).then(|| self.camera_to_pixel(&c))
    }
}

/// The camera's axes in world coordinates: forward (optical axis), right (image +u) and down
/// (image +v), all unit length and orthogonal; right is horizontal.
pub fn camera_axes(pose: &UavPose, cam: &CameraIntrinsics) -> ([f32; 3], [f32; 3], [f32; 3]) {
    let c = Camera::new(pose, cam);
    (c.forward().into(), c.right().into(), c.down().into())
}

/// World direction of the ray through pixel (u, v).
pub fn pixel_ray(pose: &UavPose, cam: &CameraIntrinsics, u: f32, v: f32) -> [f32; 3] {
    Camera::new(pose, cam).pixel_ray(u, v).into()
}

/// Where the ray through pixel (u, v) meets the ground plane z = `ground_z`, if it points down.
pub fn pixel_to_ground(
    pose: &UavPose,
    cam: &CameraIntrinsics,
    u: f32,
    v: f32,
    ground_z: f32,
) -> Option<(f32, f32)> {
    Camera::new(pose, cam)
        .pixel_to_ground(u, v, ground_z)
        .map(|p| (p.x, p.y))
}

/// Camera coordinates (right, down, forward depth) of world point p.
pub fn world_to_camera(pose: &UavPose, cam: &CameraIntrinsics, p: [f32; 3]) -> [f32; 3] {
    Camera::new(pose, cam).world_to_camera(&p.into()).into()
}

/// Pixel of world point p, if it is in front of the camera (not checked against the image size).
pub fn world_to_pixel(pose: &UavPose, cam: &CameraIntrinsics, p: [f32; 3]) -> Option<(f32, f32)> {
    Camera::new(pose, cam)
        .world_to_pixel(&p.into())
        .map(|q| (q.x, q.y))
}

/// Grid block (col, row) of pixel (u, v) in a `width` x `height` image, if inside.
pub fn pixel_to_block(u: f32, v: f32, width: u32, height: u32) -> Option<(usize, usize)> {
    if u < 0.0 || v < 0.0 || u >= width as f32 || v >= height as f32 {
        return None;
    }
    let col = ((u / width as f32) * GRID as f32) as usize;
    let row = ((v / height as f32) * GRID as f32) as usize;
    Some((col.min(GRID - 1), row.min(GRID - 1)))
}

/// Pixel of a grid position in block units (block centres at .5).
pub fn grid_to_pixel(gx: f32, gy: f32, width: u32, height: u32) -> (f32, f32) {
    (
        gx * width as f32 / GRID as f32,
        gy * height as f32 / GRID as f32,
    )
}

/// Pinhole intrinsics for a `width` x `height` image with horizontal field of view `hfov`.
pub fn intrinsics_for(width: u32, height: u32, hfov: f32, pitch: f32) -> CameraIntrinsics {
    let fx = (width as f32 / 2.0) / (hfov / 2.0).tan();
    CameraIntrinsics {
        fx,
        fy: fx,
        cx: width as f32 / 2.0,
        cy: height as f32 / 2.0,
        pitch,
        _reserved: 0.0,
    }
}

/// Step sizes of the discrete actions. The simulator owns them (the scenario's `[steps]`,
/// with these defaults: docs/scenarios.md gives the reasons) and sends them to the other
/// stages in the `world` message.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize, ZeroCopySend)]
#[serde(deny_unknown_fields, default)]
#[repr(C)]
pub struct ActionSteps {
    /// Horizontal move per step, metres (forward, back, left, right; diagonals move this far
    /// in total).
    pub horizontal_m: f32,
    /// Vertical move per step, metres.
    pub vertical_m: f32,
    /// Turn per step, degrees.
    pub yaw_deg: f32,
}

impl Default for ActionSteps {
    fn default() -> Self {
        // 4.5 m/s, 3 m/s and 60 deg/s at 30 fps.
        ActionSteps {
            horizontal_m: 0.15,
            vertical_m: 0.1,
            yaw_deg: 2.0,
        }
    }
}

impl FlightAction {
    /// Body-frame motion of one step as unit multipliers: (forward, left, up, turn left).
    /// "Up-left" etc. are the horizontal diagonals forward-left, forward-right, back-left and
    /// back-right: in the image, up is forward.
    pub fn body_motion(self) -> (f32, f32, f32, f32) {
        const D: f32 = std::f32::consts::FRAC_1_SQRT_2;
        match self {
            FlightAction::Up => (0.0, 0.0, 1.0, 0.0),
            FlightAction::Down => (0.0, 0.0, -1.0, 0.0),
            FlightAction::Left => (0.0, 1.0, 0.0, 0.0),
            FlightAction::Right => (0.0, -1.0, 0.0, 0.0),
            FlightAction::Forward => (1.0, 0.0, 0.0, 0.0),
            FlightAction::Back => (-1.0, 0.0, 0.0, 0.0),
            FlightAction::UpLeft => (D, D, 0.0, 0.0),
            FlightAction::UpRight => (D, -D, 0.0, 0.0),
            FlightAction::DownLeft => (-D, D, 0.0, 0.0),
            FlightAction::DownRight => (-D, -D, 0.0, 0.0),
            FlightAction::RotateLeft => (0.0, 0.0, 0.0, 1.0),
            FlightAction::RotateRight => (0.0, 0.0, 0.0, -1.0),
        }
    }

    /// The pose after one step of this action from `pose` (no bounds or collision checks).
    pub fn apply(self, pose: &UavPose, steps: &ActionSteps) -> UavPose {
        let (f, l, u, t) = self.body_motion();
        // The body-frame move turned into the world by the heading.
        let step = heading(pose) * Vector2::new(f, l) * steps.horizontal_m;
        let mut yaw = pose.yaw + t * steps.yaw_deg.to_radians();
        yaw = (yaw + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI;
        UavPose {
            x: pose.x + step.x,
            y: pose.y + step.y,
            z: pose.z + u * steps.vertical_m,
            yaw,
        }
    }
}

/// The move that re-centres something seen at normalised image offset (du right, dv down)
/// from the image centre, in the camera-frame terms of the 12 actions: turn when it is far to
/// the side, fly forward (diagonally when also off to a side) when it is above the centre, back
/// when it is below, sidestep when slightly off; `None` when it is centred. The simulator's
/// truth-steered controller applies it to the target's true pixel, the policy's map-steered
/// tracker to the fused map's lead peak.
pub fn recentre_action(du: f32, dv: f32) -> Option<FlightAction> {
    if du.abs() > 0.12 {
        return Some(if du > 0.0 {
            FlightAction::RotateRight
        } else {
            FlightAction::RotateLeft
        });
    }
    if dv < -0.04 {
        return Some(if du > 0.03 {
            FlightAction::UpRight
        } else if du < -0.03 {
            FlightAction::UpLeft
        } else {
            FlightAction::Forward
        });
    }
    if dv > 0.08 {
        return Some(FlightAction::Back);
    }
    if du.abs() > 0.04 {
        return Some(if du > 0.0 {
            FlightAction::Right
        } else {
            FlightAction::Left
        });
    }
    None
}

/// How far from centred the ground point `p` appears from pose `next`, for a one-step
/// look-ahead over the actions: the squared normalised image offset when `p` is in front of
/// the camera, else 10 plus the bearing error (worse than anything in view, better turned
/// towards it); plus 0.002 per square metre away from `altitude_m`, so the height stays there
/// unless moving helps. The simulator's reference controller and Rule 1's watch share it.
pub fn centring_cost(next: &UavPose, cam: &CameraIntrinsics, p: [f32; 3], altitude_m: f32) -> f32 {
    let view = match world_to_pixel(next, cam, p) {
        Some((u, v)) if cam.cx > 0.0 && cam.cy > 0.0 => {
            let du = (u - cam.cx) / (2.0 * cam.cx);
            let dv = (v - cam.cy) / (2.0 * cam.cy);
            du * du + dv * dv
        }
        _ => {
            let bearing = (p[1] - next.y).atan2(p[0] - next.x);
            let off = (bearing - next.yaw + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU)
                - std::f32::consts::PI;
            10.0 + off.abs()
        }
    };
    view + ALTITUDE_COST_PER_M2 * (next.z - altitude_m).powi(2)
}

/// What [`centring_cost`] charges per square metre away from the altitude asked for.
pub const ALTITUDE_COST_PER_M2: f32 = 0.002;

/// The action among the horizontal moves whose world direction is closest to (dx, dy), for
/// a UAV with heading `yaw`. Used by the rules to follow a planned path.
pub fn action_towards(yaw: f32, dx: f32, dy: f32) -> FlightAction {
    // Desired direction in the body frame (forward, left).
    let body = Rotation2::new(yaw).inverse_transform_vector(&Vector2::new(dx, dy));
    let (fwd, left) = (body.x, body.y);
    let mut best = FlightAction::Forward;
    let mut best_dot = f32::MIN;
    for a in FlightAction::ALL.iter().take(NUM_ACTIONS) {
        let (f, l, u, t) = a.body_motion();
        if u != 0.0 || t != 0.0 {
            continue;
        }
        let dot = f * fwd + l * left;
        if dot > best_dot {
            best_dot = dot;
            best = *a;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose() -> UavPose {
        UavPose {
            x: 10.0,
            y: -5.0,
            z: 20.0,
            yaw: 0.7,
        }
    }

    #[test]
    fn ground_points_project_back_to_their_pixel() {
        let cam = intrinsics_for(480, 480, 70f32.to_radians(), 55f32.to_radians());
        let p = pose();
        for &(u, v) in &[
            (240.0, 240.0),
            (10.0, 400.0),
            (470.0, 300.0),
            (100.0, 120.0),
        ] {
            let (x, y) = pixel_to_ground(&p, &cam, u, v, 0.0).expect("looks down");
            let (u2, v2) = world_to_pixel(&p, &cam, [x, y, 0.0]).expect("in front");
            assert!(
                (u - u2).abs() < 0.05 && (v - v2).abs() < 0.05,
                "{u},{v} -> {u2},{v2}"
            );
        }
    }

    #[test]
    fn the_image_centre_looks_ahead_and_down_along_the_heading() {
        let cam = intrinsics_for(480, 480, 70f32.to_radians(), 45f32.to_radians());
        let p = UavPose {
            x: 0.0,
            y: 0.0,
            z: 10.0,
            yaw: 0.0,
        };
        let (x, y) = pixel_to_ground(&p, &cam, 240.0, 240.0, 0.0).unwrap();
        assert!((x - 10.0).abs() < 1e-3 && y.abs() < 1e-3, "{x},{y}");
        // Image right is the UAV's right (-y when heading +x); lower rows are nearer.
        let (_, yr) = pixel_to_ground(&p, &cam, 400.0, 240.0, 0.0).unwrap();
        assert!(yr < 0.0);
        let (xn, _) = pixel_to_ground(&p, &cam, 240.0, 400.0, 0.0).unwrap();
        assert!(xn < x);
    }

    #[test]
    fn the_camera_frame_is_a_proper_rotation_with_a_horizontal_right_axis() {
        let cam = intrinsics_for(640, 480, 70f32.to_radians(), 55f32.to_radians());
        let c = Camera::new(&pose(), &cam);
        let m = c.rotation.matrix();
        assert!((m.transpose() * m - nalgebra::Matrix3::identity()).norm() < 1e-6);
        assert!((m.determinant() - 1.0).abs() < 1e-6, "right-handed");
        assert_eq!(c.right().z, 0.0);
        // The optical axis is pitched down by the camera's pitch.
        assert!((c.forward().z + cam.pitch.sin()).abs() < 1e-6);
        assert_eq!(c.centre, Point3::new(10.0, -5.0, 20.0));
    }

    #[test]
    fn a_point_along_a_pixel_ray_projects_back_to_that_pixel() {
        let cam = intrinsics_for(640, 480, 70f32.to_radians(), 30f32.to_radians());
        let c = Camera::new(&pose(), &cam);
        for &(u, v) in &[(320.0, 240.0), (5.0, 470.0), (600.0, 20.0)] {
            let p = c.centre + c.pixel_ray(u, v) * 37.0;
            let q = c.world_to_pixel(&p).expect("in front");
            assert!(
                (q.x - u).abs() < 1e-2 && (q.y - v).abs() < 1e-2,
                "{u},{v} -> {q}"
            );
            // Depth along the optical axis, not distance along the ray.
            assert!(c.world_to_camera(&p).z < 37.0);
        }
        // Behind the camera: no pixel.
        assert!(c.world_to_pixel(&(c.centre - c.forward())).is_none());
    }

    #[test]
    fn actions_move_in_the_body_frame() {
        let steps = ActionSteps::default();
        let p = UavPose {
            x: 0.0,
            y: 0.0,
            z: 10.0,
            yaw: std::f32::consts::FRAC_PI_2,
        };
        let f = FlightAction::Forward.apply(&p, &steps);
        assert!(f.x.abs() < 1e-5 && (f.y - steps.horizontal_m).abs() < 1e-5);
        let l = FlightAction::Left.apply(&p, &steps);
        assert!((l.x + steps.horizontal_m).abs() < 1e-5 && l.y.abs() < 1e-5);
        let u = FlightAction::Up.apply(&p, &steps);
        assert!((u.z - 10.0 - steps.vertical_m).abs() < 1e-6);
        let r = FlightAction::RotateRight.apply(&p, &steps);
        assert!((r.yaw - (p.yaw - steps.yaw_deg.to_radians())).abs() < 1e-6);
        assert_eq!(action_towards(p.yaw, 0.0, 1.0), FlightAction::Forward);
        assert_eq!(action_towards(p.yaw, -1.0, 1.0), FlightAction::UpLeft);
        assert_eq!(action_towards(p.yaw, 1.0, -1.0), FlightAction::DownRight);
    }

    #[test]
    fn an_action_and_its_inverse_bring_the_uav_back() {
        let steps = ActionSteps::default();
        let p = UavPose {
            x: 3.0,
            y: -2.0,
            z: 10.0,
            yaw: 0.7,
        };
        for a in FlightAction::ALL {
            assert_ne!(a.inverse(), a);
            assert_eq!(a.inverse().inverse(), a);
            let back = a.inverse().apply(&a.apply(&p, &steps), &steps);
            let moved = (back.x - p.x).abs() + (back.y - p.y).abs() + (back.z - p.z).abs();
            assert!(
                moved < 1e-5 && (back.yaw - p.yaw).abs() < 1e-6,
                "{a:?}: {back:?}"
            );
        }
    }
}
