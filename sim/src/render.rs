//! The first-person renderer: RGB, an instance mask and a depth buffer per view, and the 2-D boxes
//! derived from the mask.
//!
//! Every thing in a room is an axis-aligned box, so the renderer projects each box face that looks
//! towards the camera to a screen rectangle and, for the pixels inside it, intersects the pixel's ray
//! with the face's plane exactly (no triangle edges, no perspective interpolation): a depth test keeps
//! the nearest face. A second pass shades each pixel from its part's colour, a procedural texture of
//! the hit point and a light per face direction. Rows are split into bands rendered on several
//! threads when asked.
//!
//! Camera: eye height 1.5 m (AI2-THOR's agent camera is at about 1.58 m), vertical field of view 90
//! degrees (AI2-THOR's default `fieldOfView`), 400x300 by default; horizon tilts it down for positive
//! degrees. Boxes are `[x1, y1, x2, y2]` in pixels with `x2`, `y2` exclusive, for every instance with
//! at least [`RenderConfig::min_box_pixels`] visible pixels (default 10); an instance's distance is the
//! distance from the camera to its nearest visible pixel's surface point.

use crate::rng::lattice;
use crate::scene::{Aabb, Material, Scene, CELL};
use crate::world::AgentState;
use omt_common::objects::ObjectId;

/// Camera and detection settings.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RenderConfig {
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Vertical field of view in degrees.
    pub vfov_deg: f32,
    /// Camera height above the floor in metres.
    pub eye_height: f32,
    /// Fewest visible pixels for an instance to get a box.
    pub min_box_pixels: u32,
    /// Threads per view (row bands); 1 renders on the calling thread.
    pub threads: usize,
}

impl Default for RenderConfig {
    fn default() -> Self {
        RenderConfig {
            width: 400,
            height: 300,
            vfov_deg: 90.0,
            eye_height: 1.5,
            min_box_pixels: 10,
            threads: 1,
        }
    }
}

/// Errors in a render configuration.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RenderError {
    /// A size or angle outside what the renderer supports.
    #[error("bad render setting {0}: {1}")]
    Config(&'static str, String),
}

impl RenderConfig {
    /// Checks the ranges (size 8..=4096, field of view 20..=150 degrees, eye 0.2..=2.5 m, 1..=16 threads).
    pub fn validate(&self) -> Result<(), RenderError> {
        let bad = |what, fix: &str| Err(RenderError::Config(what, fix.to_string()));
        if !(8..=4096).contains(&self.width) || !(8..=4096).contains(&self.height) {
            return bad(
                "size",
                &format!(
                    "{}x{} is outside 8..4096 pixels: pick for example 400x300",
                    self.width, self.height
                ),
            );
        }
        if !(20.0..=150.0).contains(&self.vfov_deg) {
            return bad(
                "vfov_deg",
                &format!("{} is outside 20..150 degrees: the default is 90", self.vfov_deg),
            );
        }
        if !(0.2..=2.5).contains(&self.eye_height) {
            return bad(
                "eye_height",
                &format!("{} m is outside 0.2..2.5 m: the default is 1.5", self.eye_height),
            );
        }
        if !(1..=16).contains(&self.threads) {
            return bad("threads", &format!("{} is outside 1..16", self.threads));
        }
        Ok(())
    }
}

/// One detected instance in a view.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Detection {
    /// Index of the instance in `Scene::instances`.
    pub instance: u16,
    /// Its class id.
    pub class: ObjectId,
    /// `[x1, y1, x2, y2]` in pixels, `x2`/`y2` exclusive.
    pub bbox: [u16; 4],
    /// Visible pixels.
    pub pixels: u32,
    /// Metres from the camera to the nearest visible point.
    pub distance: f32,
}

impl Detection {
    /// Box area as a share of the image (1 = the whole view).
    pub fn area_ratio(&self, width: usize, height: usize) -> f32 {
        let w = (self.bbox[2] - self.bbox[0]) as f32;
        let h = (self.bbox[3] - self.bbox[1]) as f32;
        w * h / (width * height) as f32
    }

    /// Box centre in pixels (x, y).
    pub fn centre(&self) -> (f32, f32) {
        ((self.bbox[0] + self.bbox[2]) as f32 / 2.0, (self.bbox[1] + self.bbox[3]) as f32 / 2.0)
    }
}

/// One rendered view.
#[derive(Clone, Debug)]
pub struct View {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// RGB bytes, row-major (empty when not asked for).
    pub rgb: Vec<u8>,
    /// Per pixel: 0 for walls, floor and ceiling, else instance index + 1.
    pub instance: Vec<u16>,
    /// Per pixel: metres from the camera (infinite where nothing was hit).
    pub depth: Vec<f32>,
}

/// A box ready for rendering.
#[derive(Clone, Copy, Debug)]
struct GPart {
    aabb: Aabb,
    color: [f32; 3],
    material: Material,
    /// 0 = structure, else instance index + 1.
    instance: u16,
    /// What it is, for shading.
    kind: Kind,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Object,
    Wall,
    Ceiling,
    Other,
}

/// A scene's boxes in the renderer's form; build once per scene.
#[derive(Clone, Debug)]
pub struct Geometry {
    parts: Vec<GPart>,
    classes: Vec<ObjectId>,
}

impl Geometry {
    /// Collects instances, floor, ceiling, walls and structure. Objects come first: they are in front
    /// of the walls, so the depth test rejects most wall pixels they cover early.
    pub fn new(scene: &Scene) -> Geometry {
        let (xm, zm) = (scene.cols as f32 * CELL, scene.rows as f32 * CELL);
        let mut parts = Vec::new();
        let mut push = |p: &crate::scene::Part, instance: u16, kind: Kind| {
            parts.push(GPart { aabb: p.aabb, color: p.color, material: p.material, instance, kind });
        };
        for (k, inst) in scene.instances.iter().enumerate() {
            for p in &inst.parts {
                push(p, k as u16 + 1, Kind::Object);
            }
        }
        let floor = crate::scene::Part {
            aabb: Aabb::new([-0.1, -0.05, -0.1], [xm + 0.1, 0.0, zm + 0.1]),
            ..scene.floor
        };
        push(&floor, 0, Kind::Other);
        let ceiling = crate::scene::Part {
            aabb: Aabb::new([-0.1, scene.ceiling, -0.1], [xm + 0.1, scene.ceiling + 0.05, zm + 0.1]),
            ..scene.ceiling_part
        };
        push(&ceiling, 0, Kind::Ceiling);
        for w in &scene.walls {
            push(w, 0, Kind::Wall);
        }
        for w in &scene.structure {
            push(w, 0, Kind::Other);
        }
        Geometry { parts, classes: scene.instances.iter().map(|i| i.class).collect() }
    }
}

/// A camera pose in the world.
#[derive(Clone, Copy, Debug)]
pub struct Pose {
    /// Eye position (x, y, z).
    pub eye: [f32; 3],
    /// Heading in degrees clockwise from north (+z).
    pub yaw_deg: f32,
    /// Tilt in degrees, positive down.
    pub pitch_deg: f32,
}

impl Pose {
    /// The camera of an agent state.
    pub fn of_state(s: &AgentState, eye_height: f32) -> Pose {
        let (x, z) = Scene::cell_centre(s.x, s.z);
        Pose {
            eye: [x, eye_height, z],
            yaw_deg: s.rotation_degrees() as f32,
            pitch_deg: s.horizon_degrees() as f32,
        }
    }

    /// Forward, right and up unit vectors.
    fn basis(&self) -> ([f32; 3], [f32; 3], [f32; 3]) {
        let (sy, cy) = self.yaw_deg.to_radians().sin_cos();
        let (sp, cp) = self.pitch_deg.to_radians().sin_cos();
        let f = [sy * cp, -sp, cy * cp];
        let r = [cy, 0.0, -sy];
        // up = f x r
        let u = [f[1] * r[2] - f[2] * r[1], f[2] * r[0] - f[0] * r[2], f[0] * r[1] - f[1] * r[0]];
        (f, r, u)
    }
}

/// The renderer: settings plus scratch-free methods, shareable across threads.
#[derive(Clone, Debug)]
pub struct Renderer {
    cfg: RenderConfig,
    focal: f32,
    /// Per column, the ray's screen offset `a` (see `Cam::ab`); the same for every pose.
    cols: Vec<f32>,
    /// Per pixel, the length of the unnormalised ray `f + a r - b u`, `sqrt(1 + a^2 + b^2)`, which
    /// turns the raster's ray parameter into metres; the same for every pose, so computed once.
    ray_len: Vec<f32>,
}

impl Renderer {
    /// A renderer for `cfg` (validated).
    pub fn new(cfg: RenderConfig) -> Result<Renderer, RenderError> {
        cfg.validate()?;
        let focal = (cfg.height as f32 / 2.0) / (cfg.vfov_deg.to_radians() / 2.0).tan();
        let (w, h) = (cfg.width, cfg.height);
        let offset = |i: usize, n: usize| (i as f32 + 0.5 - n as f32 / 2.0) / focal;
        let cols: Vec<f32> = (0..w).map(|x| offset(x, w)).collect();
        let ray_len = (0..h)
            .flat_map(|y| cols.iter().map(move |&a| (1.0 + a * a + offset(y, h) * offset(y, h)).sqrt()))
            .collect();
        Ok(Renderer { cfg, focal, cols, ray_len })
    }

    /// The settings.
    pub fn config(&self) -> &RenderConfig {
        &self.cfg
    }

    /// Renders the view of agent state `s`; `rgb` false skips shading (masks and depth only).
    pub fn render_state(&self, geom: &Geometry, s: &AgentState, rgb: bool) -> View {
        self.render(geom, &Pose::of_state(s, self.cfg.eye_height), rgb)
    }

    /// Renders the view from `pose`.
    ///
    /// Rays are not stored: a pixel's (unnormalised) ray `f + a r - b u` is recomputed where needed,
    /// which keeps the raster loop in registers instead of streaming megabytes of directions.
    pub fn render(&self, geom: &Geometry, pose: &Pose, rgb: bool) -> View {
        let (w, h) = (self.cfg.width, self.cfg.height);
        let (f, r, u) = pose.basis();
        let mut depth = vec![f32::INFINITY; w * h];
        let mut pid = vec![u16::MAX; w * h];
        let mut face = vec![0u8; w * h];
        let mut out = if rgb { vec![0u8; w * h * 3] } else { Vec::new() };
        let threads = self.cfg.threads.min(h).max(1);
        let band = h.div_ceil(threads);
        let cam =
            Cam { eye: pose.eye, f, r, u, focal: self.focal, w, h, cols: &self.cols, ray_len: &self.ray_len };
        let work = |y0: usize, y1: usize, d: &mut [f32], p: &mut [u16], fc: &mut [u8], o: &mut [u8]| {
            raster(geom, &cam, y0, y1, d, p, fc);
            if rgb {
                // Shading needs the distance in metres too, and leaves it in `d`.
                shade(geom, &cam, y0, d, p, fc, o);
                return;
            }
            // The raster's depth is the parameter along the unnormalised ray; make it metres.
            for (t, &len) in d.iter_mut().zip(&cam.ray_len[y0 * w..]) {
                *t *= len;
            }
        };
        if threads == 1 {
            work(0, h, &mut depth, &mut pid, &mut face, &mut out);
        } else {
            std::thread::scope(|sc| {
                let rgb_chunks: Vec<&mut [u8]> = if rgb {
                    out.chunks_mut(band * w * 3).collect()
                } else {
                    (0..threads).map(|_| &mut [][..]).collect()
                };
                for (k, (((d, p), fc), o)) in depth
                    .chunks_mut(band * w)
                    .zip(pid.chunks_mut(band * w))
                    .zip(face.chunks_mut(band * w))
                    .zip(rgb_chunks)
                    .enumerate()
                {
                    let work = &work;
                    sc.spawn(move || {
                        let y0 = k * band;
                        work(y0, (y0 + band).min(h), d, p, fc, o);
                    });
                }
            });
        }
        let instance =
            pid.iter().map(|&p| if p == u16::MAX { 0 } else { geom.parts[p as usize].instance }).collect();
        View { width: w, height: h, rgb: out, instance, depth }
    }

    /// The boxes of a view: instances with at least `min_box_pixels` pixels, in instance order.
    pub fn detections(&self, geom: &Geometry, view: &View) -> Vec<Detection> {
        let n = geom.classes.len();
        let mut acc = vec![(u16::MAX, u16::MAX, 0u16, 0u16, 0u32, f32::INFINITY); n + 1];
        for y in 0..view.height {
            for x in 0..view.width {
                let k = y * view.width + x;
                let i = view.instance[k] as usize;
                if i == 0 {
                    continue;
                }
                let a = &mut acc[i];
                a.0 = a.0.min(x as u16);
                a.1 = a.1.min(y as u16);
                a.2 = a.2.max(x as u16 + 1);
                a.3 = a.3.max(y as u16 + 1);
                a.4 += 1;
                a.5 = a.5.min(view.depth[k]);
            }
        }
        acc.iter()
            .enumerate()
            .skip(1)
            .filter(|(_, a)| a.4 >= self.cfg.min_box_pixels)
            .map(|(i, a)| Detection {
                instance: (i - 1) as u16,
                class: geom.classes[i - 1],
                bbox: [a.0, a.1, a.2, a.3],
                pixels: a.4,
                distance: a.5,
            })
            .collect()
    }

    /// Boxes only, for state `s` (no shading).
    pub fn detect_state(&self, geom: &Geometry, s: &AgentState) -> Vec<Detection> {
        let v = self.render_state(geom, s, false);
        self.detections(geom, &v)
    }
}

struct Cam<'a> {
    eye: [f32; 3],
    f: [f32; 3],
    r: [f32; 3],
    u: [f32; 3],
    focal: f32,
    w: usize,
    h: usize,
    /// `ab(x, 0).0` of every column ([`Renderer`] computes them once).
    cols: &'a [f32],
    /// The ray length of every pixel ([`Renderer`]).
    ray_len: &'a [f32],
}

impl Cam<'_> {
    /// Screen offsets of pixel (x, y): the ray is `f + a r - b u`.
    #[inline]
    fn ab(&self, x: usize, y: usize) -> (f32, f32) {
        (
            (x as f32 + 0.5 - self.w as f32 / 2.0) / self.focal,
            (y as f32 + 0.5 - self.h as f32 / 2.0) / self.focal,
        )
    }

    fn to_cam(&self, p: [f32; 3]) -> [f32; 3] {
        let d = [p[0] - self.eye[0], p[1] - self.eye[1], p[2] - self.eye[2]];
        [dot(d, self.r), dot(d, self.u), dot(d, self.f)]
    }
}

#[inline]
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

const NEAR: f32 = 0.02;

/// Rasterises all parts into rows `y0..y1` (the slices hold exactly those rows).
#[allow(clippy::too_many_arguments)]
fn raster(
    geom: &Geometry,
    cam: &Cam,
    y0: usize,
    y1: usize,
    depth: &mut [f32],
    pid: &mut [u16],
    face: &mut [u8],
) {
    let w = cam.w;
    for (pi, part) in geom.parts.iter().enumerate() {
        let b = &part.aabb;
        for axis in 0..3 {
            let (plane, side) = if cam.eye[axis] < b.min[axis] {
                (b.min[axis], 0u8)
            } else if cam.eye[axis] > b.max[axis] {
                (b.max[axis], 1u8)
            } else {
                continue;
            };
            let (a1, a2) = ((axis + 1) % 3, (axis + 2) % 3);
            let mut corners = [[0f32; 3]; 4];
            for (k, c) in corners.iter_mut().enumerate() {
                let mut p = [0f32; 3];
                p[axis] = plane;
                p[a1] = if k == 1 || k == 2 { b.max[a1] } else { b.min[a1] };
                p[a2] = if k >= 2 { b.max[a2] } else { b.min[a2] };
                *c = cam.to_cam(p);
            }
            let Some(poly) = project(&corners, cam) else { continue };
            let ys = poly.y0.max(y0);
            let ye = poly.y1.min(y1);
            let (lo1, hi1, lo2, hi2) =
                (b.min[a1] - 1e-4, b.max[a1] + 1e-4, b.min[a2] - 1e-4, b.max[a2] + 1e-4);
            let off = plane - cam.eye[axis];
            let code = (axis as u8) * 2 + side;
            let inv_f = 1.0 / cam.focal;
            for y in ys..ye {
                let Some((xs, xe)) = poly.span(y, w) else { continue };
                let row = (y - y0) * w;
                // Along a row the ray is base + a r with a = (x + 0.5 - w/2) / focal.
                let (_, bb) = cam.ab(0, y);
                let base = [cam.f[0] - bb * cam.u[0], cam.f[1] - bb * cam.u[1], cam.f[2] - bb * cam.u[2]];
                let a0 = (0.5 - w as f32 / 2.0) * inv_f;
                for x in xs..xe {
                    let k = row + x;
                    let a = a0 + x as f32 * inv_f;
                    let t = off / (base[axis] + a * cam.r[axis]);
                    if !(t > 0.0 && t < depth[k]) {
                        continue;
                    }
                    let h1 = cam.eye[a1] + t * (base[a1] + a * cam.r[a1]);
                    let h2 = cam.eye[a2] + t * (base[a2] + a * cam.r[a2]);
                    if h1 >= lo1 && h1 <= hi1 && h2 >= lo2 && h2 <= hi2 {
                        depth[k] = t;
                        pid[k] = pi as u16;
                        face[k] = code;
                    }
                }
            }
        }
    }
}

/// A face projected to the screen: a convex polygon of up to 8 points and its row range.
struct ScreenPoly {
    pts: [[f32; 2]; 8],
    n: usize,
    y0: usize,
    y1: usize,
}

impl ScreenPoly {
    /// The pixel columns `[xs, xe)` that may be inside the polygon on row `y`, one pixel wider on each
    /// side (the exact ray test decides). For a convex polygon, its part within a row band is spanned
    /// by its edges clipped to the band.
    fn span(&self, y: usize, w: usize) -> Option<(usize, usize)> {
        let (b0, b1) = (y as f32 - 0.5, y as f32 + 1.5);
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for k in 0..self.n {
            let (p, q) = (self.pts[k], self.pts[(k + 1) % self.n]);
            let (ya, yb) = (p[1].min(q[1]), p[1].max(q[1]));
            if yb < b0 || ya > b1 {
                continue;
            }
            let dy = q[1] - p[1];
            if dy.abs() < 1e-6 {
                lo = lo.min(p[0].min(q[0]));
                hi = hi.max(p[0].max(q[0]));
                continue;
            }
            let xa = p[0] + (b0.max(ya) - p[1]) / dy * (q[0] - p[0]);
            let xb = p[0] + (b1.min(yb) - p[1]) / dy * (q[0] - p[0]);
            lo = lo.min(xa.min(xb));
            hi = hi.max(xa.max(xb));
        }
        if lo > hi {
            return None;
        }
        let xs = ((lo - 1.0).max(0.0) as usize).min(w);
        let xe = ((hi + 2.0).max(0.0) as usize).min(w);
        (xs < xe).then_some((xs, xe))
    }
}

/// Projects a face given in camera space to the screen after clipping it to the near plane.
fn project(c: &[[f32; 3]; 4], cam: &Cam) -> Option<ScreenPoly> {
    let mut pts3 = [[0f32; 3]; 8];
    let mut n = 0;
    for k in 0..4 {
        let (p, q) = (c[k], c[(k + 1) % 4]);
        if p[2] >= NEAR {
            pts3[n] = p;
            n += 1;
        }
        if (p[2] >= NEAR) != (q[2] >= NEAR) {
            let t = (NEAR - p[2]) / (q[2] - p[2]);
            pts3[n] = [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1]), NEAR];
            n += 1;
        }
    }
    if n == 0 {
        return None;
    }
    let (hw, hh) = (cam.w as f32 / 2.0, cam.h as f32 / 2.0);
    let mut pts = [[0f32; 2]; 8];
    let (mut ymin, mut ymax, mut xmin, mut xmax) =
        (f32::INFINITY, f32::NEG_INFINITY, f32::INFINITY, f32::NEG_INFINITY);
    for (s, p) in pts.iter_mut().zip(&pts3[..n]) {
        *s = [hw + cam.focal * p[0] / p[2], hh - cam.focal * p[1] / p[2]];
        ymin = ymin.min(s[1]);
        ymax = ymax.max(s[1]);
        xmin = xmin.min(s[0]);
        xmax = xmax.max(s[0]);
    }
    if xmax < -1.0 || xmin > cam.w as f32 + 1.0 {
        return None;
    }
    let y0 = ((ymin - 1.0).max(0.0) as usize).min(cam.h);
    let y1 = ((ymax + 2.0).max(0.0) as usize).min(cam.h);
    (y0 < y1).then_some(ScreenPoly { pts, n, y0, y1 })
}

/// Light by face direction: code = axis * 2 + (0 for the face at min, i.e. normal -axis; 1 for +axis).
const LIGHT: [f32; 6] = [0.72, 0.84, 0.62, 1.0, 0.66, 0.9];

/// Shades rows starting at `y0` (the slices hold those rows) and turns their depth into metres.
#[allow(clippy::too_many_arguments)]
fn shade(geom: &Geometry, cam: &Cam, y0: usize, depth: &mut [f32], pid: &[u16], face: &[u8], out: &mut [u8]) {
    let w = cam.w;
    for (row, ((pl, dl), (fl, ol))) in
        pid.chunks(w).zip(depth.chunks_mut(w)).zip(face.chunks(w).zip(out.chunks_mut(w * 3))).enumerate()
    {
        let (_, bb) = cam.ab(0, y0 + row);
        let base = [cam.f[0] - bb * cam.u[0], cam.f[1] - bb * cam.u[1], cam.f[2] - bb * cam.u[2]];
        let lens = &cam.ray_len[(y0 + row) * w..(y0 + row + 1) * w];
        for (((&p, depth), (&code, o)), (&a, &len)) in
            pl.iter().zip(dl).zip(fl.iter().zip(ol.chunks_mut(3))).zip(cam.cols.iter().zip(lens))
        {
            if p == u16::MAX {
                // Nothing was hit: the depth stays infinite.
                o.copy_from_slice(&[0, 0, 0]);
                continue;
            }
            let part = &geom.parts[p as usize];
            let t = *depth;
            let d = [base[0] + a * cam.r[0], base[1] + a * cam.r[1], base[2] + a * cam.r[2]];
            let dist = t * len;
            *depth = dist;
            let hit = [cam.eye[0] + t * d[0], cam.eye[1] + t * d[1], cam.eye[2] + t * d[2]];
            let axis = (code / 2) as usize;
            // The ceiling is lit from the room, not dark like the underside of furniture.
            let light = if part.kind == Kind::Ceiling { 0.95 } else { LIGHT[code as usize] };
            let tex = texture(part.material, hit, axis, part.instance);
            let mut s = light * tex * (1.0 - (0.045 * dist).min(0.3));
            if part.kind == Kind::Wall && hit[1] < 0.08 {
                s *= 0.55;
            }
            for (o, c) in o.iter_mut().zip(part.color) {
                // Through i32: the same bytes as a direct `as u8` once clamped, in fewer instructions.
                *o = (c * s * 255.0).clamp(0.0, 255.0) as i32 as u8;
            }
        }
    }
}

/// A brightness factor from a material's pattern at world point `p` on a face normal to `axis`.
#[inline]
fn texture(m: Material, p: [f32; 3], axis: usize, salt: u16) -> f32 {
    let (u, v) = match axis {
        0 => (p[2], p[1]),
        1 => (p[0], p[2]),
        _ => (p[0], p[1]),
    };
    let salt = salt as u32;
    match m {
        Material::Paint => 0.97 + 0.04 * lattice((u * 40.0) as i32, (v * 40.0) as i32, salt),
        Material::Wood => {
            // Planks 0.15 m wide along u with dark seams, grain stripes along them.
            let plank = floor(v / 0.15);
            let fv = v / 0.15 - plank;
            let shift = lattice(plank as i32, 7, salt) * 1.7;
            let fu = fract((u + shift) / 1.2);
            if fv < 0.05 || fu < 0.01 {
                return 0.6;
            }
            let grain = (fract(v * 60.0 + 3.0 * lattice((u * 4.0) as i32, plank as i32, salt)) - 0.5).abs();
            0.85 + 0.12 * grain + 0.12 * lattice(plank as i32, (u + shift) as i32, salt)
        }
        Material::Fabric => {
            let k = ((u * 120.0) as i32 + (v * 120.0) as i32) & 1;
            0.93 + 0.05 * k as f32 + 0.04 * lattice((u * 15.0) as i32, (v * 15.0) as i32, salt)
        }
        Material::Metal => 0.9 + 0.15 * fract(v * 3.0) + 0.03 * lattice((u * 200.0) as i32, 0, salt),
        Material::Plastic => 1.0,
        Material::Ceramic => 1.02 + 0.03 * fract(v * 2.0),
        Material::Screen => 0.8 + 0.5 * fract((u + v) * 1.5),
        Material::Glass => {
            let g = 0.9 + 0.15 * fract((u - v) * 2.0);
            if axis == 1 {
                g
            } else {
                g * 1.05
            }
        }
        Material::Tile | Material::SmallTile => {
            let size = if m == Material::Tile { 0.3 } else { 0.12 };
            let (iu, iv) = (floor(u / size), floor(v / size));
            let (fu, fv) = (u / size - iu, v / size - iv);
            if fu < 0.04 || fv < 0.04 {
                0.7
            } else {
                0.92 + 0.1 * lattice(iu as i32, iv as i32, 3)
            }
        }
        Material::Carpet => 0.88 + 0.16 * lattice((u * 90.0) as i32, (v * 90.0) as i32, 11),
        Material::Leaf => 0.6 + 0.6 * lattice((u * 25.0) as i32, (v * 25.0) as i32, salt),
        Material::Paper => {
            if fract(v * 40.0) < 0.25 {
                0.85
            } else {
                1.0
            }
        }
        Material::Stone => 0.86 + 0.2 * lattice((u * 70.0) as i32, (v * 70.0) as i32, 5),
    }
}

/// `x.floor()` without a libm call (the baseline x86-64 target has no rounding instruction, and
/// shading calls it per pixel): the same value for |x| < 2^31, which every texture coordinate of a
/// room is (metres times at most 200).
#[inline]
fn floor(x: f32) -> f32 {
    let t = x as i32 as f32;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

/// `x.fract()` (`x - x.trunc()`) without a libm call, for |x| < 2^31 like [`floor`].
#[inline]
fn fract(x: f32) -> f32 {
    x - x as i32 as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Part;
    use omt_common::objects::{object_id, RoomType};

    fn cube(c: [f32; 3], half: f32, hgt: (f32, f32)) -> Part {
        Part {
            aabb: Aabb::new([c[0] - half, hgt.0, c[2] - half], [c[0] + half, hgt.1, c[2] + half]),
            color: [0.8, 0.2, 0.2],
            material: Material::Plastic,
        }
    }

    fn renderer() -> Renderer {
        Renderer::new(RenderConfig::default()).unwrap()
    }

    /// A 6x6 room with a bowl-sized box 1 m north of the agent at (2, 2), at camera height.
    fn room_with(obj_at: [f32; 3], blocker: Option<[f32; 3]>) -> Scene {
        let mut s = Scene::empty("t", RoomType::Kitchen, 6, 6);
        s.add(object_id("Bowl").unwrap(), vec![cube(obj_at, 0.1, (1.4, 1.6))], false);
        if let Some(b) = blocker {
            s.add(object_id("Box").unwrap(), vec![cube(b, 0.2, (1.2, 1.8))], false);
        }
        s
    }

    fn state(heading: u8) -> AgentState {
        AgentState { x: 2, z: 2, heading, horizon: 1 }
    }

    #[test]
    fn an_object_ahead_is_seen_at_its_distance() {
        // Agent at (1.25, 1.25), object centred 1.0 m north: its near face is 0.9 m away.
        let s = room_with([1.25, 0.0, 2.25], None);
        let g = Geometry::new(&s);
        let d = renderer().detect_state(&g, &state(0));
        assert_eq!(d.len(), 1);
        assert!((d[0].distance - 0.9).abs() < 0.01, "{}", d[0].distance);
        let (cx, cy) = d[0].centre();
        assert!((cx - 200.0).abs() < 2.0 && (cy - 150.0).abs() < 2.0, "{cx} {cy}");
        // Facing away it is out of view.
        assert!(renderer().detect_state(&g, &state(4)).is_empty());
    }

    #[test]
    fn occluded_objects_get_no_box() {
        let s = room_with([1.25, 0.0, 2.25], Some([1.25, 0.0, 1.75]));
        let g = Geometry::new(&s);
        let d = renderer().detect_state(&g, &state(0));
        assert_eq!(d.len(), 1, "only the blocker: {d:?}");
        assert_eq!(d[0].class, object_id("Box").unwrap());
    }

    #[test]
    fn headings_turn_the_camera_clockwise() {
        // East of the agent: seen at heading 2 (east), not at 6 (west); centred, so x ~ 200.
        let s = room_with([2.25, 0.0, 1.25], None);
        let g = Geometry::new(&s);
        let d = renderer().detect_state(&g, &state(2));
        assert_eq!(d.len(), 1);
        assert!((d[0].centre().0 - 200.0).abs() < 2.0);
        assert!(renderer().detect_state(&g, &state(6)).is_empty());
        // Facing north, the east object is to the right: out of view at 90 degrees away?
        // The horizontal field of view is ~106 degrees, so a 90-degree offset is outside.
        assert!(renderer().detect_state(&g, &state(0)).is_empty());
        // At 45 degrees (heading 1) it is right of centre.
        let d = renderer().detect_state(&g, &state(1));
        assert!(d[0].centre().0 > 250.0);
    }

    #[test]
    fn looking_down_moves_things_up_in_the_image() {
        let s = room_with([1.25, 0.0, 2.25], None);
        let g = Geometry::new(&s);
        let level = renderer().detect_state(&g, &state(0))[0].centre().1;
        let down = renderer().detect_state(&g, &AgentState { horizon: 2, ..state(0) })[0].centre().1;
        let up = renderer().detect_state(&g, &AgentState { horizon: 0, ..state(0) })[0].centre().1;
        assert!(down < level && level < up, "{down} {level} {up}");
    }

    #[test]
    fn threads_give_the_same_view() {
        let scene = crate::scene::generate("FloorPlan5", 0).unwrap();
        let g = Geometry::new(&scene);
        let w = crate::world::World::new(&scene);
        let st = w.state(w.num_states() / 2);
        let one = renderer().render_state(&g, &st, true);
        let two = Renderer::new(RenderConfig { threads: 3, ..RenderConfig::default() })
            .unwrap()
            .render_state(&g, &st, true);
        assert_eq!(one.rgb, two.rgb);
        assert_eq!(one.instance, two.instance);
        assert!(one.depth.iter().all(|d| d.is_finite()), "the room is closed: every ray hits something");
    }

    #[test]
    fn small_instances_under_the_threshold_have_no_box() {
        // A 2 cm cube 3 m away covers about 1 pixel.
        let mut s = Scene::empty("t", RoomType::Kitchen, 6, 8);
        s.add(object_id("Apple").unwrap(), vec![cube([1.25, 0.0, 3.75], 0.01, (1.49, 1.51))], false);
        let g = Geometry::new(&s);
        let v = renderer().render_state(&g, &state(0), false);
        assert!(v.instance.iter().filter(|i| **i == 1).count() < 10);
        assert!(renderer().detections(&g, &v).is_empty());
    }

    #[test]
    fn the_inline_floor_and_fract_equal_the_standard_ones() {
        let mut xs =
            vec![0.0f32, -0.0, 0.5, -0.5, 1.0, -1.0, 2.999_999_8, -3.000_000_2, 1e7 + 0.5, -1e7 - 0.5];
        xs.extend((0..20_000).map(|k| (k as f32 - 10_000.0) * 0.013_7));
        for x in xs {
            assert_eq!(floor(x), x.floor(), "floor {x}");
            // Equal as values (the sign of a zero result may differ, which no texture can see).
            assert_eq!(fract(x), x.fract(), "fract {x}");
        }
    }

    #[test]
    fn bad_settings_are_named() {
        let e = Renderer::new(RenderConfig { width: 2, ..RenderConfig::default() }).unwrap_err();
        assert!(e.to_string().contains("2x300"));
        assert!(Renderer::new(RenderConfig { vfov_deg: 200.0, ..RenderConfig::default() }).is_err());
    }
}
