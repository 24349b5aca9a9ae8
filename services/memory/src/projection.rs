//! One camera view of a map: the UAV pose, the intrinsics and the image size, and the
//! projections between grid positions (block units), the ground plane and other views (the
//! ego-motion between frames), all through the camera model of `shared_types::geometry`
//! (`Camera`) so the memory agrees with the simulator that renders.

use crate::config::MemoryConfig;
use shared_types::geometry::{grid_to_pixel, pixel_to_block, Camera};
use shared_types::nalgebra::Point3;
use shared_types::{CameraIntrinsics, UavPose, GRID};

/// Why a map's pose or camera cannot be used for projection.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum GeometryError {
    #[error("UAV pose is not finite: {0:?}")]
    NonFinitePose(UavPose),
    #[error("camera intrinsics are unusable (fx, fy must be > 0, all finite): {0:?}")]
    BadIntrinsics(CameraIntrinsics),
    #[error("image size {width}x{height} is unusable (from config, or 2*cx x 2*cy)")]
    BadImageSize { width: f32, height: f32 },
}

/// The geometry of one map (built by [`View::new`], which checks it).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct View {
    pose: UavPose,
    width: u32,
    height: u32,
    /// The camera model of `pose` and the intrinsics, built once for every projection of the
    /// view.
    model: Camera,
}

impl View {
    /// Checks the pose and the camera; the image size comes from the configuration or, when
    /// that is 0, from the principal point (2 * cx, 2 * cy).
    pub fn new(
        pose: &UavPose,
        camera: &CameraIntrinsics,
        cfg: &MemoryConfig,
    ) -> Result<View, GeometryError> {
        if ![pose.x, pose.y, pose.z, pose.yaw]
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(GeometryError::NonFinitePose(*pose));
        }
        let c = camera;
        if ![c.fx, c.fy, c.cx, c.cy, c.pitch]
            .iter()
            .all(|v| v.is_finite())
            || c.fx <= 0.0
            || c.fy <= 0.0
        {
            return Err(GeometryError::BadIntrinsics(*camera));
        }
        let w = if cfg.image_width > 0 {
            cfg.image_width as f32
        } else {
            (2.0 * c.cx).round()
        };
        let h = if cfg.image_height > 0 {
            cfg.image_height as f32
        } else {
            (2.0 * c.cy).round()
        };
        if !(1.0..=100_000.0).contains(&w) || !(1.0..=100_000.0).contains(&h) {
            return Err(GeometryError::BadImageSize {
                width: w,
                height: h,
            });
        }
        Ok(View {
            pose: *pose,
            width: w as u32,
            height: h as u32,
            model: Camera::new(pose, camera),
        })
    }

    /// The UAV pose of this view.
    pub fn pose(&self) -> &UavPose {
        &self.pose
    }

    /// The camera model of this view.
    pub fn camera_model(&self) -> &Camera {
        &self.model
    }

    /// Ground point (world x, y on the plane z = `ground_z`) seen at grid position (gx, gy),
    /// or `None` if that ray does not hit the ground.
    pub fn grid_to_ground(&self, gx: f32, gy: f32, ground_z: f32) -> Option<[f32; 2]> {
        let (u, v) = grid_to_pixel(gx, gy, self.width, self.height);
        self.model
            .pixel_to_ground(u, v, ground_z)
            .map(|g| [g.x, g.y])
    }

    /// Grid position (block units, continuous, possibly outside the image) at which this view
    /// sees ground point `p`, or `None` if it is behind the camera.
    pub fn ground_to_grid(&self, p: [f32; 2], ground_z: f32) -> Option<[f32; 2]> {
        let q = self
            .model
            .world_to_pixel(&Point3::new(p[0], p[1], ground_z))?;
        let gx = q.x * GRID as f32 / self.width as f32;
        let gy = q.y * GRID as f32 / self.height as f32;
        (gx.is_finite() && gy.is_finite()).then_some([gx, gy])
    }

    /// Block (col, row) of this view that sees ground point `p`, if it is in the image.
    pub fn ground_to_block(&self, p: [f32; 2], ground_z: f32) -> Option<(usize, usize)> {
        let q = self
            .model
            .world_to_pixel(&Point3::new(p[0], p[1], ground_z))?;
        pixel_to_block(q.x, q.y, self.width, self.height)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::geometry::intrinsics_for;

    #[test]
    fn a_ground_point_seen_from_two_poses_lands_where_each_view_sees_it() {
        let cfg = MemoryConfig::default();
        let cam = intrinsics_for(480, 480, 70f32.to_radians(), 50f32.to_radians());
        let a = View::new(
            &UavPose {
                x: 0.0,
                y: 0.0,
                z: 20.0,
                yaw: 0.3,
            },
            &cam,
            &cfg,
        )
        .unwrap();
        let b = View::new(
            &UavPose {
                x: 3.0,
                y: -2.0,
                z: 22.0,
                yaw: 0.5,
            },
            &cam,
            &cfg,
        )
        .unwrap();
        assert_eq!((a.width, a.height), (480, 480));
        let g = a.grid_to_ground(6.5, 9.5, 0.0).expect("hits the ground");
        let back = a.ground_to_grid(g, 0.0).unwrap();
        assert!((back[0] - 6.5).abs() < 1e-3 && (back[1] - 9.5).abs() < 1e-3);
        let in_b = b.ground_to_grid(g, 0.0).unwrap();
        let g2 = b.grid_to_ground(in_b[0], in_b[1], 0.0).unwrap();
        assert!((g[0] - g2[0]).abs() < 1e-2 && (g[1] - g2[1]).abs() < 1e-2);
    }

    #[test]
    fn unusable_poses_and_cameras_are_refused() {
        let cfg = MemoryConfig::default();
        let cam = intrinsics_for(480, 480, 1.2, 0.8);
        let nan = UavPose {
            x: f32::NAN,
            ..UavPose::default()
        };
        assert!(matches!(
            View::new(&nan, &cam, &cfg),
            Err(GeometryError::NonFinitePose(_))
        ));
        let zero = CameraIntrinsics::default();
        assert!(matches!(
            View::new(&UavPose::default(), &zero, &cfg),
            Err(GeometryError::BadIntrinsics(_))
        ));
        let no_size = CameraIntrinsics {
            cx: 0.0,
            cy: 0.0,
            ..cam
        };
        assert!(matches!(
            View::new(&UavPose::default(), &no_size, &cfg),
            Err(GeometryError::BadImageSize { .. })
        ));
        let sized = MemoryConfig {
            image_width: 640,
            image_height: 480,
            ..cfg
        };
        assert!(View::new(&UavPose::default(), &no_size, &sized).is_ok());
    }
}
