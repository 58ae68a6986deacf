//! The egocentric renderer: RGB, depth and instance masks for pinhole and fisheye cameras at
//! any resolution, height and pitch.
//!
//! Pinhole cameras are rendered by z-buffer rasterisation of the world's convex polyhedra at
//! the camera's own intrinsics. Wide and fisheye lenses (up to 200° and beyond) are rendered
//! through a cube map of 90° pinhole views; each output pixel then takes the surface seen
//! along its own viewing ray and intersects that surface's plane exactly, so depth is exact
//! for every lens, not interpolated; only which surface a fisheye pixel sees at a silhouette
//! is decided at the cube map's resolution (about 0.75 output pixel at the image centre). The floor, ceiling and sky are closed forms per ray.
//! Everything is a pure function of the world and pose: the same seed gives the same pixels.

use lelan_data::camera::{CameraModel, DepthKind, Fisheye, Pinhole};
use nalgebra::{Matrix3, Point2};

use crate::geometry::{Pose2, V3};
use crate::texture::albedo;
use crate::world::World;

/// The lens of a camera (the models of `lelan_data::camera`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Lens {
    /// Ideal pinhole.
    Pinhole(Pinhole),
    /// Kannala-Brandt / equidistant fisheye.
    Fisheye(Fisheye),
}

/// A camera on a robot or a person: lens, mounting height and pitch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraRig {
    /// Projection model and image size.
    pub lens: Lens,
    /// Height of the optical centre above the floor, metres.
    pub height_m: f32,
    /// Downward tilt of the optical axis, radians (0 = level).
    pub pitch_down_rad: f32,
}

impl CameraRig {
    /// A pinhole camera of horizontal field of view `hfov_deg`.
    pub fn pinhole(
        width: usize,
        height: usize,
        hfov_deg: f64,
        height_m: f32,
        pitch_down_deg: f32,
    ) -> Self {
        Self {
            lens: Lens::Pinhole(Pinhole::from_hfov(width, height, hfov_deg)),
            height_m,
            pitch_down_rad: pitch_down_deg.to_radians(),
        }
    }

    /// An equidistant fisheye whose `fov_deg` spans the image width.
    pub fn fisheye(
        width: usize,
        height: usize,
        fov_deg: f64,
        height_m: f32,
        pitch_down_deg: f32,
    ) -> Self {
        Self {
            lens: Lens::Fisheye(Fisheye::equidistant(width, height, fov_deg)),
            height_m,
            pitch_down_rad: pitch_down_deg.to_radians(),
        }
    }

    /// The projection model.
    pub fn model(&self) -> &dyn CameraModel {
        match &self.lens {
            Lens::Pinhole(p) => p,
            Lens::Fisheye(f) => f,
        }
    }

    /// Image size `(width, height)`.
    pub fn size(&self) -> (usize, usize) {
        self.model().size()
    }

    /// How the rendered depth measures distance: along z for a pinhole, along the ray for a
    /// fisheye (whose rays can point sideways or backwards).
    pub fn depth_kind(&self) -> DepthKind {
        match self.lens {
            Lens::Pinhole(_) => DepthKind::AxisZ,
            Lens::Fisheye(_) => DepthKind::Range,
        }
    }

    /// Camera-to-world rotation (columns: camera x right, y down, z forward in the world) for a
    /// carrier at `pose`.
    pub fn rotation(&self, pose: &Pose2) -> Matrix3<f32> {
        let (sp, cp) = self.pitch_down_rad.sin_cos();
        let (sy, cy) = pose.yaw_rad.sin_cos();
        let forward = V3::new(cp * cy, cp * sy, -sp);
        let right = V3::new(sy, -cy, 0.0);
        let down = forward.cross(&right);
        Matrix3::from_columns(&[right, down, forward])
    }

    /// Optical centre in the world for a carrier at `pose`.
    pub fn position(&self, pose: &Pose2) -> V3 {
        V3::new(pose.x_m, pose.y_m, self.height_m)
    }
}

/// One rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// RGB, row-major, 3 bytes per pixel.
    pub rgb: Vec<u8>,
    /// Depth, metres, as `depth_kind` says; `f32::INFINITY` for sky and outside the lens.
    pub depth_m: Vec<f32>,
    /// Object instance per pixel (0: floor, walls, sky, outside the lens).
    pub instance: Vec<u16>,
    /// What `depth_m` measures.
    pub depth_kind: DepthKind,
}

impl Frame {
    /// The RGB image of the frame.
    pub fn rgb_image(&self) -> image::RgbImage {
        image::RgbImage::from_raw(self.width as u32, self.height as u32, self.rgb.clone())
            .unwrap_or_else(|| image::RgbImage::new(self.width as u32, self.height as u32))
    }
}

/// A 1×1 frame that sees nothing (no depth, no objects) and its camera: the view of
/// controller tests that feed detections or odometry by hand.
pub fn empty_view() -> (Frame, CameraRig) {
    let frame = Frame {
        width: 1,
        height: 1,
        rgb: vec![0; 3],
        depth_m: vec![f32::INFINITY],
        instance: vec![0],
        depth_kind: DepthKind::AxisZ,
    };
    (frame, CameraRig::pinhole(1, 1, 90.0, 0.5, 0.0))
}

/// A pinhole view rasterised into id buffers (the camera itself, or one face of a cube map).
#[derive(Debug, Clone)]
struct View {
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    width: usize,
    height: usize,
    /// View axes → camera axes.
    to_camera: Matrix3<f32>,
    inv_z: Vec<f32>,
    id: Vec<u32>,
}

const SKY: u32 = u32::MAX;
const FLOOR: u32 = u32::MAX - 1;
const CEILING: u32 = u32::MAX - 2;
const FACE_BITS: u32 = 5;
const NEAR_M: f32 = 0.02;

/// Renders frames of one camera rig; holds the per-pixel rays and scratch buffers.
#[derive(Debug, Clone)]
pub struct Renderer {
    rig: CameraRig,
    views: Vec<View>,
    /// Per output pixel: unit ray (camera frame), view index and pixel in it (`None`
    /// outside the lens).
    samples: Vec<Option<([f32; 3], u8, u32)>>,
}

impl Renderer {
    /// A renderer for `rig`.
    pub fn new(rig: CameraRig) -> Self {
        let (w, h) = rig.size();
        let model = rig.model();
        let rays: Vec<Option<V3>> = (0..w * h)
            .map(|i| {
                model
                    .unproject(&Point2::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5))
                    .map(|r| V3::new(r.x as f32, r.y as f32, r.z as f32).normalize())
            })
            .collect();
        match rig.lens {
            Lens::Pinhole(p) => {
                let view = View::new(
                    p.fx as f32,
                    p.fy as f32,
                    p.cx as f32,
                    p.cy as f32,
                    w,
                    h,
                    Matrix3::identity(),
                );
                let samples = rays
                    .iter()
                    .enumerate()
                    .map(|(i, r)| r.map(|r| ([r.x, r.y, r.z], 0u8, i as u32)))
                    .collect();
                Self {
                    rig,
                    views: vec![view],
                    samples,
                }
            }
            Lens::Fisheye(f) => {
                // Cube faces sized so a face pixel is ~0.75 of a fisheye pixel at the centre.
                let px_per_rad = f.fx.max(f.fy) as f32;
                let side = ((px_per_rad * std::f32::consts::FRAC_PI_2) * 1.33)
                    .ceil()
                    .max(8.0) as usize;
                let faces = cube_faces();
                let mut used = [false; 6];
                let mut chosen = Vec::with_capacity(rays.len());
                for r in &rays {
                    chosen.push(r.map(|r| {
                        let face = face_of(&r);
                        used[face] = true;
                        (r, face)
                    }));
                }
                let mut index = [u8::MAX; 6];
                let mut views = Vec::new();
                for (k, &m) in faces.iter().enumerate() {
                    if used[k] {
                        index[k] = views.len() as u8;
                        let c = side as f32 / 2.0;
                        views.push(View::new(c, c, c, c, side, side, m));
                    }
                }
                let samples = chosen
                    .into_iter()
                    .map(|c| {
                        c.map(|(r, face)| {
                            let view = &views[index[face] as usize];
                            let rv = view.to_camera.transpose() * r;
                            let u = (view.fx * rv.x / rv.z + view.cx).clamp(0.0, side as f32 - 1.0);
                            let v = (view.fy * rv.y / rv.z + view.cy).clamp(0.0, side as f32 - 1.0);
                            (
                                [r.x, r.y, r.z],
                                index[face],
                                (v as u32) * side as u32 + u as u32,
                            )
                        })
                    })
                    .collect();
                Self {
                    rig,
                    views,
                    samples,
                }
            }
        }
    }

    /// The rig this renderer draws.
    pub fn rig(&self) -> &CameraRig {
        &self.rig
    }

    /// Moves the camera up or down (a walker's head bob) without recomputing the rays.
    pub fn set_height(&mut self, height_m: f32) {
        self.rig.height_m = height_m;
    }

    /// Renders `world` seen by the rig carried at `pose`.
    pub fn render(&mut self, world: &World, pose: &Pose2) -> Frame {
        let (w, h) = self.rig.size();
        let rotation = self.rig.rotation(pose);
        let centre = self.rig.position(pose);
        for view in &mut self.views {
            view.rasterise(world, &centre, &(rotation * view.to_camera));
        }
        let mut frame = Frame {
            width: w,
            height: h,
            rgb: vec![0; w * h * 3],
            depth_m: vec![f32::INFINITY; w * h],
            instance: vec![0; w * h],
            depth_kind: self.rig.depth_kind(),
        };
        let light = world.lighting;
        let to_light = V3::from(light.to_light);
        let polys = world.polyhedra();
        let axis_z = matches!(self.rig.lens, Lens::Pinhole(_));
        for (i, s) in self.samples.iter().enumerate() {
            let Some((ray_c, view, pixel)) = s else {
                continue;
            };
            let ray_c = V3::from(*ray_c);
            let ray = rotation * ray_c;
            let id = self.views[*view as usize].id[*pixel as usize];
            let hit = match id {
                SKY => None,
                FLOOR => Some((-centre.z / ray.z, V3::z(), world.floor, 0)),
                CEILING => Some((
                    (world.ceiling_m.unwrap_or(f32::INFINITY) - centre.z) / ray.z,
                    -V3::z(),
                    world.ceiling,
                    0,
                )),
                _ => {
                    let poly = &polys[(id >> FACE_BITS) as usize];
                    let (idx, n) = &poly.faces[(id & ((1 << FACE_BITS) - 1)) as usize];
                    let denom = n.dot(&ray);
                    let t = (n.dot(&poly.vertices[idx[0] as usize]) - n.dot(&centre)) / denom;
                    // A pixel at a silhouette may see a neighbour's face it misses: keep the
                    // cube sample's distance then.
                    let t = if denom < -1e-4 && t > 0.0 {
                        t
                    } else {
                        let view = &self.views[*view as usize];
                        1.0 / view.inv_z[*pixel as usize] / (view.to_camera.transpose() * ray_c).z
                    };
                    Some((t, *n, poly.material, poly.instance))
                }
            };
            let colour = match hit {
                None => {
                    let up = ray.z.max(0.0);
                    let (a, b) = (light.sky_horizon, light.sky_zenith);
                    [0, 1, 2].map(|c| a[c] + (b[c] - a[c]) * up)
                }
                Some((t, n, material, instance)) => {
                    let p = centre + ray * t;
                    frame.depth_m[i] = if axis_z { t * ray_c.z } else { t };
                    frame.instance[i] = instance;
                    let base = albedo(&material, p, n);
                    let diffuse = n.dot(&to_light).max(0.0);
                    // Indoors a little light also comes from below the key light's side.
                    let fill = 0.15 * (-n.dot(&to_light)).max(0.0);
                    [0, 1, 2].map(|c| {
                        base[c] * (light.ambient_rgb[c] + light.key_rgb[c] * (diffuse + fill))
                    })
                }
            };
            for (out, c) in frame.rgb[3 * i..3 * i + 3].iter_mut().zip(colour) {
                *out = (c.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
            }
        }
        frame
    }
}

impl View {
    fn new(
        fx: f32,
        fy: f32,
        cx: f32,
        cy: f32,
        width: usize,
        height: usize,
        to_camera: Matrix3<f32>,
    ) -> Self {
        Self {
            fx,
            fy,
            cx,
            cy,
            width,
            height,
            to_camera,
            inv_z: vec![0.0; width * height],
            id: vec![SKY; width * height],
        }
    }

    /// Fills the id and inverse-depth buffers; `to_world` maps view axes to world axes.
    fn rasterise(&mut self, world: &World, centre: &V3, to_world: &Matrix3<f32>) {
        let (w, h) = (self.width, self.height);
        // Floor, ceiling and sky in closed form per pixel (inverse depth along the view z).
        for v in 0..h {
            let yn = (v as f32 + 0.5 - self.cy) / self.fy;
            for u in 0..w {
                let xn = (u as f32 + 0.5 - self.cx) / self.fx;
                let ray = to_world * V3::new(xn, yn, 1.0);
                let k = v * w + u;
                if ray.z < -1e-7 {
                    self.inv_z[k] = -ray.z / centre.z;
                    self.id[k] = FLOOR;
                } else if let (Some(top), true) = (world.ceiling_m, ray.z > 1e-7) {
                    self.inv_z[k] = ray.z / (top - centre.z).max(1e-3);
                    self.id[k] = CEILING;
                } else {
                    self.inv_z[k] = 0.0;
                    self.id[k] = SKY;
                }
            }
        }
        let to_view = to_world.transpose();
        // Side planes of the view frustum (unnormalised), for bounding-sphere culling.
        let planes = [
            V3::new(self.fx, 0.0, self.cx),
            V3::new(-self.fx, 0.0, w as f32 - self.cx),
            V3::new(0.0, self.fy, self.cy),
            V3::new(0.0, -self.fy, h as f32 - self.cy),
        ]
        .map(|p| p / p.norm());
        let mut cam: Vec<V3> = Vec::with_capacity(32);
        let mut poly_in: Vec<V3> = Vec::with_capacity(16);
        let mut clipped: Vec<V3> = Vec::with_capacity(16);
        let mut screen: Vec<(f32, f32)> = Vec::with_capacity(16);
        for (pi, poly) in world.polyhedra().iter().enumerate() {
            let c = to_view * (poly.centre - centre);
            if c.z < NEAR_M - poly.radius_m || planes.iter().any(|p| p.dot(&c) < -poly.radius_m) {
                continue;
            }
            cam.clear();
            cam.extend(poly.vertices.iter().map(|v| to_view * (v - centre)));
            for (fi, (idx, n_world)) in poly.faces.iter().enumerate() {
                let n = to_view * n_world;
                let d = n.dot(&cam[idx[0] as usize]);
                if d > -1e-6 {
                    continue; // facing away (the camera is behind the face's plane)
                }
                poly_in.clear();
                poly_in.extend(idx.iter().map(|&i| cam[i as usize]));
                clip_near(&poly_in, &mut clipped);
                if clipped.len() < 3 {
                    continue;
                }
                screen.clear();
                screen.extend(
                    clipped
                        .iter()
                        .map(|p| (self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy)),
                );
                // 1/z on the face's plane n·p = d is linear in the pixel coordinates.
                let a = n.x / (self.fx * d);
                let b = n.y / (self.fy * d);
                let c0 = (n.z - n.x * self.cx / self.fx - n.y * self.cy / self.fy) / d;
                let id = ((pi as u32) << FACE_BITS) | fi as u32;
                self.fill(&screen, a, b, c0, id);
            }
        }
    }

    /// Scan-converts a convex screen polygon, keeping the nearest surface per pixel centre.
    fn fill(&mut self, poly: &[(f32, f32)], a: f32, b: f32, c: f32, id: u32) {
        let (vmin, vmax) = poly
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p.1), hi.max(p.1))
            });
        let row0 = ((vmin - 0.5).ceil().max(0.0)) as usize;
        let row1 = ((vmax - 0.5).ceil().min(self.height as f32)).max(0.0) as usize;
        for row in row0..row1 {
            let yc = row as f32 + 0.5;
            let (mut xl, mut xr) = (f32::INFINITY, f32::NEG_INFINITY);
            for k in 0..poly.len() {
                let (p, q) = (poly[k], poly[(k + 1) % poly.len()]);
                if (p.1 <= yc && q.1 > yc) || (q.1 <= yc && p.1 > yc) {
                    let x = p.0 + (yc - p.1) * (q.0 - p.0) / (q.1 - p.1);
                    xl = xl.min(x);
                    xr = xr.max(x);
                }
            }
            if xl > xr {
                continue;
            }
            let col0 = ((xl - 0.5).ceil().max(0.0)) as usize;
            let col1 = ((xr - 0.5).ceil().min(self.width as f32)).max(0.0) as usize;
            let base = row * self.width;
            let mut inv = a * (col0 as f32 + 0.5) + b * yc + c;
            for col in col0..col1 {
                let k = base + col;
                if inv > self.inv_z[k] {
                    self.inv_z[k] = inv;
                    self.id[k] = id;
                }
                inv += a;
            }
        }
    }
}

/// Sutherland-Hodgman clipping of a polygon to `z ≥ NEAR_M`.
fn clip_near(input: &[V3], out: &mut Vec<V3>) {
    out.clear();
    for k in 0..input.len() {
        let (p, q) = (input[k], input[(k + 1) % input.len()]);
        let (pin, qin) = (p.z >= NEAR_M, q.z >= NEAR_M);
        if pin {
            out.push(p);
        }
        if pin != qin {
            let t = (NEAR_M - p.z) / (q.z - p.z);
            out.push(p + (q - p) * t);
        }
    }
}

/// Cube-map faces: view axes (right, down, forward) → camera axes.
fn cube_faces() -> [Matrix3<f32>; 6] {
    let m = |r: [f32; 3], d: [f32; 3], f: [f32; 3]| {
        Matrix3::from_columns(&[V3::from(r), V3::from(d), V3::from(f)])
    };
    [
        m([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]), // +z forward
        m([0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]), // +x right
        m([0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]), // −x left
        m([1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]), // +y down
        m([1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]), // −y up
        m([-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]), // −z back
    ]
}

/// The cube face a camera-frame ray leaves through.
fn face_of(r: &V3) -> usize {
    let (ax, ay, az) = (r.x.abs(), r.y.abs(), r.z.abs());
    if az >= ax && az >= ay {
        if r.z > 0.0 { 0 } else { 5 }
    } else if ax >= ay {
        if r.x > 0.0 { 1 } else { 2 }
    } else if r.y > 0.0 {
        3
    } else {
        4
    }
}
