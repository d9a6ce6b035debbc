//! The target: a dhow-like vessel (dark hull, tall lateen sail) as a triangle mesh, in its
//! body frame (x to the bow, y to port, z up, origin on the waterline amidships).

use crate::error::{Error, Result};

/// One flat-shaded triangle: corners in body metres and a linear RGB colour in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triangle {
    /// The three corners, metres in the hull's frame.
    pub v: [[f32; 3]; 3],
    /// Base colour before lighting.
    pub color: [f32; 3],
}

/// Dhow proportions.
#[derive(Debug, Clone, PartialEq)]
pub struct DhowConfig {
    /// Length overall, metres (the MBZIRC targets are 6 to 22 m).
    pub length_m: f32,
    /// Beam, metres.
    pub beam_m: f32,
    /// Deck height above the waterline amidships, metres.
    pub freeboard_m: f32,
    /// Height of the sail's peak above the waterline, metres.
    pub sail_peak_m: f32,
    /// Sail plane's angle to the centreline, radians (sheeted out, so it shows from astern).
    pub sail_angle_rad: f32,
}

impl Default for DhowConfig {
    fn default() -> Self {
        DhowConfig {
            length_m: 14.0,
            beam_m: 4.6,
            freeboard_m: 1.6,
            sail_peak_m: 15.0,
            sail_angle_rad: 25f32.to_radians(),
        }
    }
}

const HULL: [f32; 3] = [0.035, 0.045, 0.09];
const STRIPE: [f32; 3] = [0.55, 0.45, 0.32];
const DECK: [f32; 3] = [0.35, 0.24, 0.14];
const SAIL: [f32; 3] = [0.62, 0.50, 0.33];
const CABIN: [f32; 3] = [0.80, 0.76, 0.68];
const SPAR: [f32; 3] = [0.18, 0.12, 0.07];

/// The dhow as built: its mesh and the dimensions the servo and collision check need.
#[derive(Debug, Clone)]
pub struct Dhow {
    /// Proportions it was built from.
    pub config: DhowConfig,
    /// The mesh.
    pub triangles: Vec<Triangle>,
}

fn quad(
    out: &mut Vec<Triangle>,
    a: [f32; 3],
    b: [f32; 3],
    c: [f32; 3],
    d: [f32; 3],
    color: [f32; 3],
) {
    out.push(Triangle {
        v: [a, b, c],
        color,
    });
    out.push(Triangle {
        v: [a, c, d],
        color,
    });
}

/// An axis-aligned box `[x0, x1] x [y0, y1] x [z0, z1]` as twelve triangles.
fn cuboid(out: &mut Vec<Triangle>, lo: [f32; 3], hi: [f32; 3], color: [f32; 3]) {
    let p = |i: usize| {
        [
            if i & 1 == 0 { lo[0] } else { hi[0] },
            if i & 2 == 0 { lo[1] } else { hi[1] },
            if i & 4 == 0 { lo[2] } else { hi[2] },
        ]
    };
    for (a, b, c, d) in [
        (0, 1, 3, 2),
        (4, 5, 7, 6),
        (0, 1, 5, 4),
        (2, 3, 7, 6),
        (0, 2, 6, 4),
        (1, 3, 7, 5),
    ] {
        quad(out, p(a), p(b), p(c), p(d), color);
    }
}

impl Dhow {
    /// Builds the mesh; refuses proportions that make no vessel.
    pub fn new(config: DhowConfig) -> Result<Self> {
        let c = &config;
        let finite = [
            c.length_m,
            c.beam_m,
            c.freeboard_m,
            c.sail_peak_m,
            c.sail_angle_rad,
        ]
        .iter()
        .all(|v| v.is_finite());
        if !(finite
            && c.length_m > 1.0
            && c.beam_m > 0.2
            && c.freeboard_m > 0.1
            && c.sail_peak_m > c.freeboard_m * 2.0)
        {
            return Err(Error::InvalidConfig(format!("dhow {c:?} is not a vessel")));
        }
        let (half_l, half_b, f) = (c.length_m / 2.0, c.beam_m / 2.0, c.freeboard_m);
        let mut tris = Vec::new();
        // Hull stations from the transom (u = -1) to the stem (u = 1).
        const N: usize = 14;
        let station = |i: usize| {
            let u = -1.0 + 2.0 * i as f32 / N as f32;
            let width = if u > 0.0 {
                (1.0 - u * u).max(0.0).powf(0.45)
            } else {
                1.0 - 0.3 * u * u
            };
            let deck_z = f * (1.0 + 0.45 * u * u + 0.15 * u.max(0.0));
            let deck = [u * half_l, half_b * width, deck_z];
            let stripe = [u * half_l * 0.99, half_b * width * 0.97, deck_z * 0.78];
            let water = [u * half_l * 0.9, half_b * width * 0.8, 0.0];
            (water, stripe, deck)
        };
        let mirror = |p: [f32; 3]| [p[0], -p[1], p[2]];
        for i in 0..N {
            let (w0, s0, d0) = station(i);
            let (w1, s1, d1) = station(i + 1);
            for side in [false, true] {
                let m = |p| if side { mirror(p) } else { p };
                quad(&mut tris, m(w0), m(w1), m(s1), m(s0), HULL);
                quad(&mut tris, m(s0), m(s1), m(d1), m(d0), STRIPE);
            }
            let inset = |p: [f32; 3]| [p[0], p[1] * 0.92, p[2] - 0.05];
            quad(
                &mut tris,
                inset(d0),
                inset(d1),
                inset(mirror(d1)),
                inset(mirror(d0)),
                DECK,
            );
        }
        let (w, s, d) = station(0);
        quad(&mut tris, w, mirror(w), mirror(s), s, HULL);
        quad(&mut tris, s, mirror(s), mirror(d), d, STRIPE);
        // A deckhouse aft, its roof light.
        let aft = -0.6 * half_l;
        cuboid(
            &mut tris,
            [aft - 0.12 * c.length_m, -half_b * 0.55, f],
            [aft + 0.1 * c.length_m, half_b * 0.55, f * 1.85],
            CABIN,
        );
        // Mast, a little forward of amidships.
        let mast_x = 0.12 * c.length_m;
        let mast_top = c.sail_peak_m * 0.55;
        cuboid(
            &mut tris,
            [mast_x - 0.15, -0.15, f],
            [mast_x + 0.15, 0.15, mast_top],
            SPAR,
        );
        // The lateen sail: tack at the bow, clew aft, peak high over the stern, rotated about
        // the mast by the sheeting angle.
        let (sa, ca) = c.sail_angle_rad.sin_cos();
        let rot = |[x, y, z]: [f32; 3]| {
            let dx = x - mast_x;
            [mast_x + dx * ca - y * sa, dx * sa + y * ca, z]
        };
        let tack = rot([0.46 * c.length_m, 0.0, f * 1.5]);
        let clew = rot([-0.36 * c.length_m, 0.0, f * 1.9]);
        let peak = rot([-0.30 * c.length_m, 0.0, c.sail_peak_m]);
        let belly = rot([0.0, 0.35, (f * 1.7 + c.sail_peak_m) * 0.45]);
        for (a, b) in [(tack, clew), (clew, peak), (peak, tack)] {
            tris.push(Triangle {
                v: [a, b, belly],
                color: SAIL,
            });
        }
        // A small mizzen sail over the stern.
        let mz = -0.36 * c.length_m;
        let mizzen_top = c.sail_peak_m * 0.55;
        cuboid(
            &mut tris,
            [mz - 0.1, -0.1, f * 1.85],
            [mz + 0.1, 0.1, mizzen_top],
            SPAR,
        );
        let mrot = |[x, y, z]: [f32; 3]| {
            let dx = x - mz;
            [mz + dx * ca - y * sa, dx * sa + y * ca, z]
        };
        tris.push(Triangle {
            v: [
                mrot([mz + 0.1, 0.0, mizzen_top]),
                mrot([mz + 0.1, 0.0, f * 2.1]),
                mrot([mz - 0.2 * c.length_m, 0.0, f * 2.1]),
            ],
            color: SAIL,
        });
        // The yard along the sail's leading edge.
        let spar = 0.12;
        let lift = |p: [f32; 3], dz: f32| [p[0], p[1], p[2] + dz];
        quad(
            &mut tris,
            lift(tack, -spar),
            lift(peak, -spar),
            lift(peak, spar),
            lift(tack, spar),
            SPAR,
        );
        Ok(Dhow {
            config,
            triangles: tris,
        })
    }

    /// Height of the highest point above the waterline, metres: what the box height measures.
    pub fn height_m(&self) -> f32 {
        self.triangles
            .iter()
            .flat_map(|t| t.v.iter().map(|p| p[2]))
            .fold(0.0, f32::max)
    }

    /// Half length and half beam of the hull's footprint, for collisions.
    pub fn half_extents(&self) -> [f32; 2] {
        [self.config.length_m / 2.0, self.config.beam_m / 2.0]
    }
}
