//! A small ray-cast renderer for the simulator's camera: sky with clouds, a sea with Fresnel
//! reflection and ripples, and the target dhow rasterised with a depth buffer. Rendered at
//! `supersample`x resolution and box-filtered, so a far vessel's few pixels are anti-aliased
//! the way a real lens blurs them; haze is applied per sub-pixel from its true ray length.

use image::RgbImage;
use rayon::prelude::*;

use super::camera::PinholeCamera;
use super::vessel::Dhow;
use crate::error::{Error, Result};
use crate::haze::{Depth, HazeConfig, synthesize};
use crate::rng::{Rng, value_noise};

/// A position and heading on the sea plane (x east, y north, yaw counter-clockwise from east).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Pose {
    /// East, metres.
    pub x: f32,
    /// North, metres.
    pub y: f32,
    /// Heading, radians.
    pub yaw: f32,
}

/// Where the camera looks from: the USV's pose plus the hull's pitch and roll.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CameraPose {
    /// Position and heading of the optical axis.
    pub pose: Pose,
    /// Nose-down pitch, radians.
    pub pitch: f32,
    /// Starboard-down roll, radians.
    pub roll: f32,
}

/// One camera frame and what was really in it.
#[derive(Debug, Clone)]
pub struct RenderedFrame {
    /// The scene without weather or noise.
    pub clear: RgbImage,
    /// What the camera delivers: weather and pixel noise applied.
    pub image: RgbImage,
    /// The target's projected box `[x1, y1, x2, y2]` in pixels, clipped to the image, when
    /// it is in front of the camera and within the far clip.
    pub truth: Option<[f32; 4]>,
    /// The same for each other vessel in the scene ([`Renderer::render_scene`]), in order.
    pub others: Vec<Option<[f32; 4]>>,
}

/// Renders frames for one camera.
#[derive(Debug, Clone)]
pub struct Renderer {
    /// The camera.
    pub camera: PinholeCamera,
    /// Sub-pixels per pixel side (2 by default).
    pub supersample: u32,
    /// Seed of the cloud field.
    pub sky_seed: u64,
}

type Vec3 = [f32; 3];

fn dot(a: Vec3, b: Vec3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn scale(a: Vec3, k: f32) -> Vec3 {
    [a[0] * k, a[1] * k, a[2] * k]
}
fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn normalize(a: Vec3) -> Vec3 {
    scale(a, 1.0 / dot(a, a).sqrt().max(1e-12))
}
fn mix(a: Vec3, b: Vec3, t: f32) -> Vec3 {
    add(scale(a, 1.0 - t), scale(b, t))
}
fn smoothstep(lo: f32, hi: f32, x: f32) -> f32 {
    let t = ((x - lo) / (hi - lo)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

const SKY_HORIZON: Vec3 = [0.86, 0.89, 0.92];
const SKY_ZENITH: Vec3 = [0.40, 0.60, 0.84];
const CLOUD: Vec3 = [0.97, 0.97, 0.98];
const WATER: Vec3 = [0.40, 0.44, 0.53];
const FOAM: Vec3 = [0.93, 0.94, 0.95];
const CLOUD_HEIGHT_M: f32 = 800.0;

/// Camera axes (forward, right, up) in world coordinates.
struct Basis {
    origin: Vec3,
    f: Vec3,
    r: Vec3,
    u: Vec3,
}

impl Basis {
    fn new(pose: &CameraPose, height: f32) -> Self {
        let (sy, cy) = pose.pose.yaw.sin_cos();
        let (sp, cp) = pose.pitch.sin_cos();
        let f = [cy * cp, sy * cp, -sp];
        let r0 = [sy, -cy, 0.0];
        let u0 = cross(r0, f);
        let (sr, cr) = pose.roll.sin_cos();
        Basis {
            origin: [pose.pose.x, pose.pose.y, height],
            f,
            r: add(scale(r0, cr), scale(u0, -sr)),
            u: add(scale(u0, cr), scale(r0, sr)),
        }
    }

    fn to_camera(&self, p: Vec3) -> Vec3 {
        let d = sub(p, self.origin);
        [dot(d, self.f), dot(d, self.r), dot(d, self.u)]
    }

    /// Unit ray through a sub-pixel centre.
    fn ray(&self, cam: &PinholeCamera, x: f32, y: f32) -> Vec3 {
        let (cx, cy) = cam.centre();
        let k = cam.focal_px();
        normalize(add(
            self.f,
            add(scale(self.r, (x - cx) / k), scale(self.u, -(y - cy) / k)),
        ))
    }
}

impl Default for Renderer {
    fn default() -> Self {
        Renderer {
            camera: PinholeCamera::default(),
            supersample: 2,
            sky_seed: 7,
        }
    }
}

impl Renderer {
    /// A renderer for this camera.
    pub fn new(camera: PinholeCamera) -> Result<Self> {
        camera.validate()?;
        Ok(Renderer {
            camera,
            ..Renderer::default()
        })
    }

    fn background(&self, basis: &Basis, dir: Vec3, wakes: &[Wake]) -> (Vec3, f32) {
        if dir[2] > 0.0 {
            let e = dir[2].asin();
            let mut c = mix(SKY_HORIZON, SKY_ZENITH, smoothstep(0.0, 0.9, e));
            let t = CLOUD_HEIGHT_M / dir[2].max(1e-3);
            let (px, py) = (basis.origin[0] + dir[0] * t, basis.origin[1] + dir[1] * t);
            let s = self.sky_seed;
            let n = 0.55 * value_noise(s, px / 700.0, py / 700.0)
                + 0.3 * value_noise(s + 1, px / 260.0, py / 260.0)
                + 0.15 * value_noise(s + 2, px / 90.0, py / 90.0);
            let cloud = smoothstep(0.5, 0.8, n) * smoothstep(0.01, 0.12, e);
            c = mix(c, CLOUD, cloud * 0.85);
            (c, f32::INFINITY)
        } else {
            let t = basis.origin[2] / (-dir[2]).max(1e-6);
            let (px, py) = (basis.origin[0] + dir[0] * t, basis.origin[1] + dir[1] * t);
            let cos_i = -dir[2];
            let fresnel = 0.02 + 0.98 * (1.0 - cos_i).powi(5);
            let ripple = 0.6 * value_noise(self.sky_seed + 9, px / 2.2, py / 1.3)
                + 0.4 * value_noise(self.sky_seed + 10, px / 0.8, py / 0.5);
            let amp = 0.14 * (-t / 50.0).exp();
            let c = scale(mix(WATER, SKY_HORIZON, fresnel), 1.0 + amp * (ripple - 0.5));
            let foam =
                wakes.iter().map(|w| w.foam(px, py)).fold(0.0, f32::max) * (0.4 + 0.6 * ripple);
            (mix(c, FOAM, foam.clamp(0.0, 1.0)), t)
        }
    }

    /// Renders the target seen from the camera, with optional haze, and the camera's noise
    /// drawn from `noise_seed`.
    pub fn render(
        &self,
        camera_pose: &CameraPose,
        target: &Pose,
        dhow: &Dhow,
        haze: Option<&HazeConfig>,
        noise_seed: u64,
    ) -> Result<RenderedFrame> {
        self.render_scene(camera_pose, &[(*target, dhow)], haze, noise_seed)
    }

    /// Renders several vessels, hiding one another where they overlap; the first is the
    /// target ([`RenderedFrame::truth`]), the rest [`RenderedFrame::others`].
    pub fn render_scene(
        &self,
        camera_pose: &CameraPose,
        vessels: &[(Pose, &Dhow)],
        haze: Option<&HazeConfig>,
        noise_seed: u64,
    ) -> Result<RenderedFrame> {
        if vessels.is_empty() {
            return Err(Error::InvalidInput(
                "a scene needs at least the target vessel".to_string(),
            ));
        }
        self.camera.validate()?;
        if !(1..=4).contains(&self.supersample) {
            return Err(Error::InvalidConfig(format!(
                "supersample {} is not 1 to 4",
                self.supersample
            )));
        }
        let ss = self.supersample;
        let cam = PinholeCamera {
            width: self.camera.width * ss,
            height: self.camera.height * ss,
            ..self.camera.clone()
        };
        let (w, h) = (cam.width as usize, cam.height as usize);
        let basis = Basis::new(camera_pose, cam.height_m);
        let wakes: Vec<Wake> = vessels.iter().map(|(p, d)| Wake::new(p, d)).collect();
        let mut color = vec![0f32; w * h * 3];
        let mut depth = vec![0f32; w * h];
        color
            .par_chunks_mut(w * 3)
            .zip(depth.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, (crow, drow))| {
                for x in 0..w {
                    let dir = basis.ray(&cam, x as f32 + 0.5, y as f32 + 0.5);
                    let (c, d) = self.background(&basis, dir, &wakes);
                    crow[x * 3..x * 3 + 3].copy_from_slice(&c);
                    drow[x] = d;
                }
            });
        let mut boxes = vessels.iter().map(|(pose, dhow)| {
            self.rasterize(&cam, &basis, pose, dhow, &mut color, &mut depth)
                .map(|b| b.map(|v| v / ss as f32))
        });
        let truth = boxes.next().flatten();
        let others: Vec<_> = boxes.collect();
        let quantize = |v: &[f32]| -> Vec<u8> {
            v.iter()
                .map(|c| (c * 255.0).round().clamp(0.0, 255.0) as u8)
                .collect()
        };
        let clear_ss = RgbImage::from_raw(cam.width, cam.height, quantize(&color))
            .expect("sized for the frame");
        let hazy_ss = match haze {
            Some(cfg) => synthesize(&clear_ss, &Depth::Map(depth), cfg)?.image,
            None => clear_ss.clone(),
        };
        let clear = downsample(&clear_ss, ss);
        let mut image = downsample(&hazy_ss, ss);
        if self.camera.noise_sigma > 0.0 {
            let mut rng = Rng::new(noise_seed);
            let sigma = self.camera.noise_sigma as f64 * 255.0;
            for v in image.iter_mut() {
                *v = (*v as f64 + rng.normal() * sigma).round().clamp(0.0, 255.0) as u8;
            }
        }
        Ok(RenderedFrame {
            clear,
            image,
            truth,
            others,
        })
    }

    /// Draws the dhow into the sub-pixel buffers; returns its clipped box
    /// in sub-pixels.
    fn rasterize(
        &self,
        cam: &PinholeCamera,
        basis: &Basis,
        target: &Pose,
        dhow: &Dhow,
        color: &mut [f32],
        depth: &mut [f32],
    ) -> Option<[f32; 4]> {
        let (st, ct) = target.yaw.sin_cos();
        let centre = basis.to_camera([target.x, target.y, 0.0]);
        if centre[0].hypot(centre[1]) > cam.far_m {
            return None;
        }
        let light = normalize([-0.4, 0.3, 0.85]);
        let world = dhow.triangles.iter().map(|tri| {
            let v = tri
                .v
                .map(|[x, y, z]| [target.x + x * ct - y * st, target.y + x * st + y * ct, z]);
            let n = normalize(cross(sub(v[1], v[0]), sub(v[2], v[0])));
            (v, scale(tri.color, 0.5 + 0.5 * dot(n, light).abs()))
        });
        let bbox = draw_mesh(cam, basis, world, |i, t, lit| {
            if t < depth[i] {
                depth[i] = t;
                color[i * 3..i * 3 + 3].copy_from_slice(&lit);
            }
        })?;
        let (w, h) = (cam.width as f32, cam.height as f32);
        let clipped = [
            bbox[0].clamp(0.0, w),
            bbox[1].clamp(0.0, h),
            bbox[2].clamp(0.0, w),
            bbox[3].clamp(0.0, h),
        ];
        (clipped[0] < clipped[2] && clipped[1] < clipped[3]).then_some(clipped)
    }
}

/// Scan-converts world-space triangles with lit colours, calling `plot(pixel, ray length,
/// colour)` for every covered sub-pixel centre; returns the projected box of all triangles
/// in front of the camera.
fn draw_mesh(
    cam: &PinholeCamera,
    basis: &Basis,
    triangles: impl Iterator<Item = ([Vec3; 3], Vec3)>,
    mut plot: impl FnMut(usize, f32, Vec3),
) -> Option<[f32; 4]> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut bbox = [
        f32::INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NEG_INFINITY,
    ];
    for (world, lit) in triangles {
        let camv = world.map(|p| basis.to_camera(p));
        if camv.iter().any(|p| p[0] < 0.5) {
            continue;
        }
        let px: Vec<(f32, f32)> = camv.iter().filter_map(|p| cam.project(*p)).collect();
        for &(x, y) in &px {
            bbox = [
                bbox[0].min(x),
                bbox[1].min(y),
                bbox[2].max(x),
                bbox[3].max(y),
            ];
        }
        let area =
            (px[1].0 - px[0].0) * (px[2].1 - px[0].1) - (px[2].0 - px[0].0) * (px[1].1 - px[0].1);
        if area.abs() < 1e-6 {
            continue;
        }
        let n = cross(sub(world[1], world[0]), sub(world[2], world[0]));
        let denom = dot(n, sub(world[0], basis.origin));
        let lo = |f: fn(&(f32, f32)) -> f32| px.iter().map(f).fold(f32::INFINITY, f32::min);
        let hi = |f: fn(&(f32, f32)) -> f32| px.iter().map(f).fold(0.0, f32::max);
        let (x0, x1) = (
            lo(|p| p.0).floor().max(0.0) as usize,
            (hi(|p| p.0).ceil() as usize).min(w),
        );
        let (y0, y1) = (
            lo(|p| p.1).floor().max(0.0) as usize,
            (hi(|p| p.1).ceil() as usize).min(h),
        );
        for y in y0..y1 {
            for x in x0..x1 {
                let (sx, sy) = (x as f32 + 0.5, y as f32 + 0.5);
                let edge = |a: (f32, f32), b: (f32, f32)| {
                    ((b.0 - a.0) * (sy - a.1) - (b.1 - a.1) * (sx - a.0)) * area.signum()
                };
                if edge(px[0], px[1]) < 0.0 || edge(px[1], px[2]) < 0.0 || edge(px[2], px[0]) < 0.0
                {
                    continue;
                }
                let dn = dot(n, basis.ray(cam, sx, sy));
                if dn.abs() > 1e-12 && denom / dn > 0.0 {
                    plot(y * w + x, denom / dn, lit);
                }
            }
        }
    }
    (bbox[0] < bbox[2]).then_some(bbox)
}

/// White water around the target: a bow wave along the stem and a widening wake astern.
struct Wake {
    pose: Pose,
    half_l: f32,
    half_b: f32,
}

impl Wake {
    fn new(pose: &Pose, dhow: &Dhow) -> Self {
        let [half_l, half_b] = dhow.half_extents();
        Wake {
            pose: *pose,
            half_l,
            half_b,
        }
    }

    /// Foam cover in [0, 1] at a sea point.
    fn foam(&self, x: f32, y: f32) -> f32 {
        let (s, c) = self.pose.yaw.sin_cos();
        let (dx, dy) = (x - self.pose.x, y - self.pose.y);
        let (bx, by) = (dx * c + dy * s, -dx * s + dy * c);
        let behind = -bx - self.half_l * 0.85;
        if behind > 0.0 && behind < 30.0 {
            let spread = self.half_b * 0.8 + 0.18 * behind;
            let edge = 1.0 - (by.abs() / spread);
            return edge.max(0.0).sqrt() * (1.0 - behind / 30.0) * 0.9;
        }
        let along = bx.abs() / self.half_l;
        if along < 1.05 {
            let hull = self.half_b * (1.0 - along.min(1.0).powi(2)).max(0.0).sqrt() * 0.8;
            let gap = by.abs() - hull;
            if (0.0..0.6).contains(&gap) {
                return (1.0 - gap / 0.6) * if bx > 0.0 { 0.9 } else { 0.5 };
            }
        }
        0.0
    }
}

/// Box filter by an integer factor.
fn downsample(img: &RgbImage, k: u32) -> RgbImage {
    if k == 1 {
        return img.clone();
    }
    let (w, h) = (img.width() / k, img.height() / k);
    let n = k * k;
    RgbImage::from_fn(w, h, |x, y| {
        let mut acc = [0u32; 3];
        for dy in 0..k {
            for dx in 0..k {
                let p = img.get_pixel(x * k + dx, y * k + dy).0;
                for c in 0..3 {
                    acc[c] += p[c] as u32;
                }
            }
        }
        image::Rgb(acc.map(|a| ((a + n / 2) / n) as u8))
    })
}
