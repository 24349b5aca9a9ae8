//! A software rasteriser: the ground by per-row ray casting into the baked ground texture,
//! then triangles (buildings, trees, people, umbrella, vehicles) with a depth buffer, flat
//! shading and procedural patterns. Writes RGB8 straight into the caller's buffer (the
//! loaned shared-memory sample).

use crate::world::Ground;
use shared_types::geometry::Camera;
use shared_types::nalgebra::{Point3, Vector3};
use shared_types::{CameraIntrinsics, UavPose};

/// Surface patterns evaluated at the world position of each pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    Flat,
    /// Horizontal stripes of `period` metres alternating with `alt`.
    Stripes {
        period: f32,
        alt: [u8; 3],
    },
    /// A 3D checkerboard of `period` metres alternating with `alt`.
    Checks {
        period: f32,
        alt: [u8; 3],
    },
    /// Building windows: a grid of dark panes on the walls.
    Windows,
}

/// One triangle in world coordinates.
#[derive(Debug, Clone, Copy)]
pub struct Tri {
    pub v: [[f32; 3]; 3],
    pub colour: [u8; 3],
    pub pattern: Pattern,
}

/// Appends an oriented box (centre, half extents, yaw) as 12 triangles (10 without a bottom).
pub fn push_box(
    out: &mut Vec<Tri>,
    c: [f32; 3],
    h: [f32; 3],
    yaw: f32,
    colour: [u8; 3],
    pattern: Pattern,
) {
    let (s, co) = yaw.sin_cos();
    let corner = |sx: f32, sy: f32, sz: f32| {
        let (lx, ly) = (sx * h[0], sy * h[1]);
        [
            c[0] + lx * co - ly * s,
            c[1] + lx * s + ly * co,
            c[2] + sz * h[2],
        ]
    };
    let p = [
        corner(-1.0, -1.0, -1.0),
        corner(1.0, -1.0, -1.0),
        corner(1.0, 1.0, -1.0),
        corner(-1.0, 1.0, -1.0),
        corner(-1.0, -1.0, 1.0),
        corner(1.0, -1.0, 1.0),
        corner(1.0, 1.0, 1.0),
        corner(-1.0, 1.0, 1.0),
    ];
    let quads = [
        [0, 1, 5, 4],
        [1, 2, 6, 5],
        [2, 3, 7, 6],
        [3, 0, 4, 7],
        [4, 5, 6, 7],
    ];
    for q in quads {
        out.push(Tri {
            v: [p[q[0]], p[q[1]], p[q[2]]],
            colour,
            pattern,
        });
        out.push(Tri {
            v: [p[q[0]], p[q[2]], p[q[3]]],
            colour,
            pattern,
        });
    }
}

/// Appends a low-poly ellipsoid (a UV sphere of 8 x 5 facets).
pub fn push_ellipsoid(
    out: &mut Vec<Tri>,
    c: [f32; 3],
    r: [f32; 3],
    colour: [u8; 3],
    shade_seed: u32,
) {
    const SLICES: usize = 8;
    const STACKS: usize = 5;
    let pt = |i: usize, j: usize| {
        let th = std::f32::consts::TAU * i as f32 / SLICES as f32;
        let ph = std::f32::consts::PI * j as f32 / STACKS as f32;
        [
            c[0] + r[0] * ph.sin() * th.cos(),
            c[1] + r[1] * ph.sin() * th.sin(),
            c[2] + r[2] * ph.cos(),
        ]
    };
    for j in 0..STACKS {
        for i in 0..SLICES {
            let (a, b, cc, d) = (pt(i, j), pt(i + 1, j), pt(i + 1, j + 1), pt(i, j + 1));
            // Facet-to-facet colour variation gives the canopy texture to see.
            let k = ((i * 7 + j * 13) as u32 ^ shade_seed) % 5;
            let col = [
                colour[0].saturating_add((k * 6) as u8),
                colour[1].saturating_add((k * 9) as u8),
                colour[2].saturating_add((k * 4) as u8),
            ];
            if j > 0 {
                out.push(Tri {
                    v: [a, b, cc],
                    colour: col,
                    pattern: Pattern::Flat,
                });
            }
            if j + 1 < STACKS {
                out.push(Tri {
                    v: [a, cc, d],
                    colour: col,
                    pattern: Pattern::Flat,
                });
            }
        }
    }
}

/// Appends a flat disc (an octagon fan) at height z: the open umbrella seen from above.
pub fn push_disc(out: &mut Vec<Tri>, c: [f32; 3], radius: f32, colour: [u8; 3], alt: [u8; 3]) {
    const N: usize = 8;
    for i in 0..N {
        let a0 = std::f32::consts::TAU * i as f32 / N as f32;
        let a1 = std::f32::consts::TAU * (i + 1) as f32 / N as f32;
        let p0 = [
            c[0] + radius * a0.cos(),
            c[1] + radius * a0.sin(),
            c[2] - 0.15,
        ];
        let p1 = [
            c[0] + radius * a1.cos(),
            c[1] + radius * a1.sin(),
            c[2] - 0.15,
        ];
        out.push(Tri {
            v: [c, p0, p1],
            colour: if i % 2 == 0 { colour } else { alt },
            pattern: Pattern::Flat,
        });
    }
}

/// Reusable buffers of the rasteriser.
pub struct Renderer {
    /// Inverse depth (1 / forward distance) per pixel; 0 is infinitely far.
    depth: Vec<f32>,
    /// Horizontal bands rendered in parallel (1 = on the calling thread).
    threads: usize,
}

/// The rows `row0..row0 + rows` of the image, of the depth buffer and, in a labelled
/// render, of the label buffer.
struct Band<'a> {
    row0: usize,
    rows: usize,
    out: &'a mut [u8],
    depth: &'a mut [f32],
    labels: Option<&'a mut [u16]>,
}

/// The label of a pixel that shows the ground (`Renderer::render_labelled`).
pub const LABEL_GROUND: u16 = 0;
/// The label of a pixel that shows the sky.
pub const LABEL_SKY: u16 = u16::MAX;

/// What every band needs to know of the frame.
struct View<'a> {
    ground: &'a Ground,
    tris: &'a [&'a [Tri]],
    /// In a labelled render, one label per triangle of `tris`, set by set.
    tri_labels: Option<&'a [&'a [u16]]>,
    sun: [f32; 3],
    pose: &'a UavPose,
    cam: &'a CameraIntrinsics,
    width: usize,
    stride: usize,
}

impl<'a> View<'a> {
    /// The view of a plain render (no labels).
    fn new(
        ground: &'a Ground,
        tris: &'a [&'a [Tri]],
        sun: [f32; 3],
        pose: &'a UavPose,
        cam: &'a CameraIntrinsics,
        width: usize,
        stride: usize,
    ) -> Self {
        View {
            ground,
            tris,
            tri_labels: None,
            sun,
            pose,
            cam,
            width,
            stride,
        }
    }
}

/// What one render produced, for tests and stats.
#[derive(Debug, Default, Clone, Copy)]
pub struct RenderStats {
    pub triangles_drawn: u32,
    pub pixels_written: u32,
}

const SKY: [u8; 3] = [150, 185, 220];
const NEAR: f32 = 0.05;

impl Default for Renderer {
    fn default() -> Self {
        Self::new()
    }
}

impl Renderer {
    pub fn new() -> Self {
        Renderer {
            depth: Vec::new(),
            threads: 1,
        }
    }

    /// Renders in `threads` horizontal bands at once (scoped threads; 1 = no threads). The
    /// image is the same bit for bit whatever the count: every pixel sees the same triangles in
    /// the same order.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.clamp(1, 16);
    }

    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Renders the scene seen from `pose` with `cam` into `out` (`stride` bytes per row).
    /// `sun` is the unit direction towards the sun.
    #[allow(clippy::too_many_arguments)]
    pub fn render(
        &mut self,
        ground: &Ground,
        tris: &[&[Tri]],
        sun: [f32; 3],
        pose: &UavPose,
        cam: &CameraIntrinsics,
        width: usize,
        height: usize,
        stride: usize,
        out: &mut [u8],
    ) -> RenderStats {
        let view = View::new(ground, tris, sun, pose, cam, width, stride);
        self.render_view(&view, height, out, None)
    }

    /// `render`, and also what every pixel shows: `labels[v * width + u]` is the label of the
    /// triangle drawn there (`tri_labels` holds one per triangle of `tris`, set by set),
    /// `LABEL_GROUND` or `LABEL_SKY`. The image is the same bit for bit as `render`'s. For
    /// diagnostics and evaluation truth (which object a pixel shows); the pipeline's frames use
    /// `render`. Sets whose label count differs from their triangle count are labelled by
    /// their first label (or `LABEL_GROUND` when they have none): give every triangle one.
    /// A label buffer shorter than `width * height` is not written.
    #[allow(clippy::too_many_arguments)]
    pub fn render_labelled(
        &mut self,
        ground: &Ground,
        tris: &[&[Tri]],
        tri_labels: &[&[u16]],
        sun: [f32; 3],
        pose: &UavPose,
        cam: &CameraIntrinsics,
        width: usize,
        height: usize,
        stride: usize,
        out: &mut [u8],
        labels: &mut [u16],
    ) -> RenderStats {
        let view = View {
            tri_labels: Some(tri_labels),
            ..View::new(ground, tris, sun, pose, cam, width, stride)
        };
        self.render_view(&view, height, out, Some(labels))
    }

    fn render_view(
        &mut self,
        view: &View<'_>,
        height: usize,
        out: &mut [u8],
        labels: Option<&mut [u16]>,
    ) -> RenderStats {
        let (width, stride) = (view.width, view.stride);
        let n = width * height;
        if self.depth.len() < n {
            self.depth.resize(n, 0.0);
        }
        // A label buffer too short for the frame is not written (the caller sized it wrong).
        let labels = labels.and_then(|l| l.get_mut(..n));
        let bands = self.threads.min(height.max(1));
        let depth = &mut self.depth[..n];
        if bands <= 1 || out.len() < height * stride {
            return render_band(
                view,
                Band {
                    row0: 0,
                    rows: height,
                    out,
                    depth,
                    labels,
                },
            );
        }
        // Split the rows into `bands` nearly equal bands; the last takes the rest.
        let per = height.div_ceil(bands);
        let mut parts = Vec::with_capacity(bands);
        let (mut out_rest, mut depth_rest) = (&mut out[..height * stride], depth);
        let mut labels_rest = labels;
        let mut row0 = 0;
        while row0 < height {
            let rows = per.min(height - row0);
            let (o, o_rest) = out_rest.split_at_mut((rows * stride).min(out_rest.len()));
            let (d, d_rest) = depth_rest.split_at_mut(rows * width);
            let (l, l_rest) = match labels_rest {
                Some(l) => {
                    let (a, b) = l.split_at_mut(rows * width);
                    (Some(a), Some(b))
                }
                None => (None, None),
            };
            parts.push(Band {
                row0,
                rows,
                out: o,
                depth: d,
                labels: l,
            });
            out_rest = o_rest;
            depth_rest = d_rest;
            labels_rest = l_rest;
            row0 += rows;
        }
        let mut stats = RenderStats::default();
        std::thread::scope(|scope| {
            let mut last = None;
            let mut handles = Vec::with_capacity(parts.len());
            for (k, band) in parts.into_iter().enumerate() {
                if k == 0 {
                    last = Some(band);
                } else {
                    handles.push(scope.spawn(move || render_band(view, band)));
                }
            }
            if let Some(band) = last {
                stats.add(render_band(view, band));
            }
            for h in handles {
                if let Ok(s) = h.join() {
                    stats.add(s);
                }
            }
        });
        stats
    }
}

impl RenderStats {
    fn add(&mut self, o: RenderStats) {
        self.triangles_drawn += o.triangles_drawn;
        self.pixels_written += o.pixels_written;
    }
}

/// Renders one band of rows: the ground, then every triangle clipped to the band.
fn render_band(view: &View<'_>, band: Band<'_>) -> RenderStats {
    let View {
        ground,
        tris,
        tri_labels,
        sun,
        pose,
        cam,
        width,
        stride,
    } = *view;
    let Band {
        row0,
        rows,
        out,
        depth,
        mut labels,
    } = band;
    let camera = Camera::new(pose, cam);
    let (f, r, d) = (camera.forward(), camera.right(), camera.down());
    let mut stats = RenderStats::default();
    // Ground: each row's rays meet z = 0 at one depth (the right axis is horizontal).
    for v in row0..row0 + rows {
        let local = v - row0;
        // The ray through the row's first pixel centre, forward + y down + x right (summed in
        // this order); the row's other pixels step along the right axis from it.
        let n = camera.normalised(0.5, v as f32 + 0.5);
        let ray = f + d * n.y + r * n.x;
        let dz = ray.z;
        let row = &mut out[local * stride..local * stride + width * 3];
        let depth_row = &mut depth[local * width..(local + 1) * width];
        let label_row = labels
            .as_deref_mut()
            .map(|l| &mut l[local * width..(local + 1) * width]);
        if dz >= -1e-6 {
            for px in row.chunks_exact_mut(3) {
                px.copy_from_slice(&SKY);
            }
            depth_row.fill(0.0);
            if let Some(l) = label_row {
                l.fill(LABEL_SKY);
            }
            continue;
        }
        if let Some(l) = label_row {
            l.fill(LABEL_GROUND);
        }
        let t = -pose.z / dz;
        let mut gx = pose.x + t * ray.x;
        let mut gy = pose.y + t * ray.y;
        let (sx, sy) = (t * r.x / cam.fx, t * r.y / cam.fx);
        let inv_t = 1.0 / t;
        for (px, dep) in row.chunks_exact_mut(3).zip(depth_row.iter_mut()) {
            px.copy_from_slice(&ground.sample(gx, gy));
            *dep = inv_t;
            gx += sx;
            gy += sy;
        }
    }
    // Triangles.
    let sun = Vector3::from(sun);
    for (set_index, set) in tris.iter().enumerate() {
        let set_labels = tri_labels.and_then(|l| l.get(set_index)).copied();
        for (tri_index, tri) in set.iter().enumerate() {
            let label = set_labels.map(|l| {
                l.get(tri_index)
                    .or(l.first())
                    .copied()
                    .unwrap_or(LABEL_GROUND)
            });
            let w = tri.v.map(Point3::from);
            let c = w.map(|p| camera.world_to_camera(&p));
            if c[0].z < NEAR && c[1].z < NEAR && c[2].z < NEAR {
                continue;
            }
            // Flat shading from the world normal (two-sided).
            let nrm = (w[1] - w[0]).cross(&(w[2] - w[0]));
            let len = nrm.norm();
            if len < 1e-9 {
                continue;
            }
            let lambert = (nrm.dot(&sun) / len).abs();
            let shade = 0.5 + 0.5 * lambert;
            let verts = [(c[0], w[0]), (c[1], w[1]), (c[2], w[2])];
            let mut poly = [(Vector3::zeros(), Point3::origin()); 4];
            let count = clip_near(&verts, &mut poly);
            for k in 1..count.saturating_sub(1) {
                let v = [poly[0], poly[k], poly[k + 1]];
                let band = (row0, rows);
                // Two call sites of the inlined rasteriser, so the plain render's inner loop
                // has no label test at all.
                let drawn = match (label, labels.as_deref_mut()) {
                    (Some(id), Some(l)) => raster(
                        v,
                        tri,
                        shade,
                        &camera,
                        width,
                        stride,
                        band,
                        out,
                        depth,
                        Some((id, l)),
                    ),
                    _ => raster(
                        v, tri, shade, &camera, width, stride, band, out, depth, None,
                    ),
                };
                if drawn > 0 {
                    stats.triangles_drawn += 1;
                    stats.pixels_written += drawn;
                }
            }
        }
    }
    stats
}

/// Rasterises one clipped triangle. Barycentrics, inverse depth and the perspective-
/// divided world position are affine in screen space, so each row is set up once, only the
/// pixels inside the triangle are visited (the row's span is solved from the three edge
/// functions), and the depth buffer holds inverse depth so the test needs no division.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn raster(
    v: [(Vector3<f32>, Point3<f32>); 3],
    tri: &Tri,
    shade: f32,
    camera: &Camera,
    width: usize,
    stride: usize,
    (row0, rows): (usize, usize),
    out: &mut [u8],
    depth: &mut [f32],
    mut labels: Option<(u16, &mut [u16])>,
) -> u32 {
    // Pixel and inverse depth of each vertex.
    let proj = |c: &Vector3<f32>| {
        let q = camera.camera_to_pixel(c);
        (q.x, q.y, 1.0 / c.z)
    };
    let p = [proj(&v[0].0), proj(&v[1].0), proj(&v[2].0)];
    let area = (p[1].0 - p[0].0) * (p[2].1 - p[0].1) - (p[2].0 - p[0].0) * (p[1].1 - p[0].1);
    if area.abs() < 1e-6 || !area.is_finite() {
        return 0;
    }
    let min_y = p
        .iter()
        .map(|q| q.1)
        .fold(f32::MAX, f32::min)
        .floor()
        .max(row0 as f32) as isize;
    let max_y = (p.iter().map(|q| q.1).fold(f32::MIN, f32::max).ceil() as isize)
        .min((row0 + rows) as isize - 1);
    let min_xf = p
        .iter()
        .map(|q| q.0)
        .fold(f32::MAX, f32::min)
        .floor()
        .max(0.0);
    let max_xf = p
        .iter()
        .map(|q| q.0)
        .fold(f32::MIN, f32::max)
        .ceil()
        .min(width as f32 - 1.0);
    if max_y < min_y || max_xf < min_xf {
        return 0;
    }
    let inv_area = 1.0 / area;
    // w_i(x, y) = a_i x + b_i y + c_i for the barycentric of vertex i.
    let edge = |j: usize, k: usize| {
        let (xj, yj, xk, yk) = (p[j].0, p[j].1, p[k].0, p[k].1);
        // (xj - x)(yk - y) - (xk - x)(yj - y), divided by the area.
        let a = (yj - yk) * inv_area;
        let b = (xk - xj) * inv_area;
        let c = (xj * yk - xk * yj) * inv_area;
        (a, b, c)
    };
    let e = [edge(1, 2), edge(2, 0), edge(0, 1)];
    let attr = |vals: [f32; 3]| {
        (
            e[0].0 * vals[0] + e[1].0 * vals[1] + e[2].0 * vals[2],
            e[0].1 * vals[0] + e[1].1 * vals[1] + e[2].1 * vals[2],
            e[0].2 * vals[0] + e[1].2 * vals[1] + e[2].2 * vals[2],
        )
    };
    let iz = attr([p[0].2, p[1].2, p[2].2]);
    let patterned = tri.pattern != Pattern::Flat;
    let wx = attr([v[0].1[0] * p[0].2, v[1].1[0] * p[1].2, v[2].1[0] * p[2].2]);
    let wy = attr([v[0].1[1] * p[0].2, v[1].1[1] * p[1].2, v[2].1[1] * p[2].2]);
    let wz = attr([v[0].1[2] * p[0].2, v[1].1[2] * p[1].2, v[2].1[2] * p[2].2]);
    let base = [
        (tri.colour[0] as f32 * shade) as u8,
        (tri.colour[1] as f32 * shade) as u8,
        (tri.colour[2] as f32 * shade) as u8,
    ];
    let mut written = 0;
    for py in min_y..=max_y {
        let yc = py as f32 + 0.5;
        // The span of x where all three barycentrics are >= 0.
        let (mut lo, mut hi) = (min_xf + 0.5, max_xf + 0.5);
        for &(a, b, c) in &e {
            let r = b * yc + c;
            if a.abs() < 1e-12 {
                if r < 0.0 {
                    hi = lo - 1.0;
                }
            } else if a > 0.0 {
                lo = lo.max(-r / a);
            } else {
                hi = hi.min(-r / a);
            }
        }
        if hi < lo {
            continue;
        }
        let x0 = ((lo - 0.5).ceil().max(min_xf)) as usize;
        let x1 = ((hi - 0.5).floor().min(max_xf)) as isize;
        if (x1) < x0 as isize {
            continue;
        }
        let xc0 = x0 as f32 + 0.5;
        let mut inv_z = iz.0 * xc0 + iz.1 * yc + iz.2;
        let (mut ax, mut ay, mut az) = (
            wx.0 * xc0 + wx.1 * yc + wx.2,
            wy.0 * xc0 + wy.1 * yc + wy.2,
            wz.0 * xc0 + wz.1 * yc + wz.2,
        );
        let local = py as usize - row0;
        let row_depth = &mut depth[local * width..(local + 1) * width];
        let row_out = &mut out[local * stride..local * stride + width * 3];
        let mut row_labels = labels
            .as_mut()
            .map(|(id, l)| (*id, &mut l[local * width..(local + 1) * width]));
        for px in x0..=x1 as usize {
            if inv_z > row_depth[px] {
                row_depth[px] = inv_z;
                if let Some((id, l)) = row_labels.as_mut() {
                    l[px] = *id;
                }
                let col = if patterned {
                    let z = 1.0 / inv_z;
                    pattern_colour(tri.pattern, base, [ax * z, ay * z, az * z], shade)
                } else {
                    base
                };
                row_out[px * 3..px * 3 + 3].copy_from_slice(&col);
                written += 1;
            }
            inv_z += iz.0;
            ax += wx.0;
            ay += wy.0;
            az += wz.0;
        }
    }
    written
}

fn pattern_colour(pattern: Pattern, base: [u8; 3], w: [f32; 3], shade: f32) -> [u8; 3] {
    let alt_shaded = |alt: [u8; 3]| {
        [
            (alt[0] as f32 * shade) as u8,
            (alt[1] as f32 * shade) as u8,
            (alt[2] as f32 * shade) as u8,
        ]
    };
    match pattern {
        Pattern::Flat => base,
        Pattern::Stripes { period, alt } => {
            if ((w[2] / period).floor() as i32) & 1 == 0 {
                base
            } else {
                alt_shaded(alt)
            }
        }
        Pattern::Checks { period, alt } => {
            let k = (w[0] / period).floor() as i32
                + (w[1] / period).floor() as i32
                + (w[2] / period).floor() as i32;
            if k & 1 == 0 {
                base
            } else {
                alt_shaded(alt)
            }
        }
        Pattern::Windows => {
            let a = w[0] + w[1];
            let fz = (w[2] / 3.0).fract();
            let fa = (a / 2.5).fract();
            if w[2] > 1.0 && (0.35..0.75).contains(&fz) && (0.3..0.7).contains(&fa) {
                [40, 55, 70]
            } else {
                base
            }
        }
    }
}

/// Clips a triangle (camera coords, world coords) against the near plane; returns the
/// polygon's vertex count (0, 3 or 4).
fn clip_near(
    v: &[(Vector3<f32>, Point3<f32>); 3],
    out: &mut [(Vector3<f32>, Point3<f32>); 4],
) -> usize {
    let mut n = 0;
    for i in 0..3 {
        let a = v[i];
        let b = v[(i + 1) % 3];
        let (ina, inb) = (a.0.z >= NEAR, b.0.z >= NEAR);
        if ina && n < 4 {
            out[n] = a;
            n += 1;
        }
        if ina != inb {
            let t = (NEAR - a.0.z) / (b.0.z - a.0.z);
            if n < 4 {
                // p + t (q - p), not nalgebra's lerp (which rounds differently).
                out[n] = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
                n += 1;
            }
        }
    }
    n
}
