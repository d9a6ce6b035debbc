//! Paired training data: `Clear/N_indoor_GT.jpg` with `Hazed/N_indoor_hazy.jpg`, matched by N
//! (the layout of the paper's USV_Dataset). Either frame may be a `.png` instead: a vessel a few
//! levels above the haze is of the size of JPEG's quantisation, and lossless pairs keep it.
//! `DIR/boxes.csv` (`n,x1,y1,x2,y2`, written by `sim_dataset`), where present, gives the vessel's
//! box in frame N, for a loss that weights the vessel's pixels up.

use std::collections::BTreeMap;
use std::ops::RangeInclusive;
use std::path::{Path, PathBuf};

use image::RgbImage;

use crate::error::{Error, Result};
use crate::imageio::load_rgb;

/// One clear / hazy pair.
#[derive(Debug, Clone)]
pub struct Pair {
    /// Frame number N.
    pub index: u32,
    /// The clear frame's file.
    pub clear_path: PathBuf,
    /// The hazy frame's file.
    pub hazy_path: PathBuf,
    /// The clear frame.
    pub clear: RgbImage,
    /// The hazy frame.
    pub hazy: RgbImage,
    /// The vessel's box `[x1, y1, x2, y2]` in the frame's pixels, where `boxes.csv` gives one.
    pub vessel: Option<[f32; 4]>,
}

/// All pairs of a data directory, decoded.
#[derive(Debug)]
pub struct PairedDataset {
    /// Pairs in order of N.
    pub pairs: Vec<Pair>,
}

/// The files `N{stem}.jpg` or `N{stem}.png` of `dir`, by N; both for one N is an error.
fn numbered(dir: &Path, stem: &str) -> Result<BTreeMap<u32, PathBuf>> {
    let mut out = BTreeMap::new();
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    for entry in entries {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let Some(n) = [".jpg", ".png"]
            .iter()
            .find_map(|ext| name.strip_suffix(ext))
            .and_then(|n| n.strip_suffix(stem))
            .and_then(|n| n.parse::<u32>().ok())
        else {
            continue;
        };
        if let Some(other) = out.insert(n, path.clone()) {
            return Err(Error::BadImage {
                path,
                reason: format!("frame {n} is also {}: keep one of them", other.display()),
            });
        }
    }
    Ok(out)
}

/// The vessel boxes of `DIR/boxes.csv` by frame number; none when the file is absent.
fn vessel_boxes(dir: &Path) -> Result<BTreeMap<u32, [f32; 4]>> {
    let path = dir.join("boxes.csv");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(BTreeMap::new()),
        Err(e) => return Err(Error::io(&path, e)),
    };
    let mut out = BTreeMap::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let bad = |reason: String| {
            Error::InvalidInput(format!("{} line {}: {reason}", path.display(), i + 1))
        };
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let (n, rest) = (fields[0], &fields[1..]);
        let n: u32 = n
            .parse()
            .map_err(|_| bad(format!("`{n}` is not a frame number")))?;
        let b: Vec<f32> = rest.iter().filter_map(|v| v.parse().ok()).collect();
        let [x1, y1, x2, y2] = b[..] else {
            return Err(bad(format!("`{line}` is not n,x1,y1,x2,y2")));
        };
        if !(b.iter().all(|v| v.is_finite()) && x1 <= x2 && y1 <= y2) {
            return Err(bad(format!("box {b:?} is not x1 <= x2, y1 <= y2")));
        }
        if out.insert(n, [x1, y1, x2, y2]).is_some() {
            return Err(bad(format!("frame {n} has a second box")));
        }
    }
    Ok(out)
}

impl PairedDataset {
    /// Lists `DIR/Clear` and `DIR/Hazed` (`N_indoor_GT.jpg`, `N_indoor_hazy.jpg`, or `.png`),
    /// pairs them by N, skips the numbers in `exclude` (a held-out validation block), and decodes
    /// every frame, with its vessel box where `boxes.csv` has one. A frame without its partner, a
    /// frame in both formats, an unreadable frame, a malformed box or an empty directory is an
    /// error naming the file.
    pub fn open(
        dir: &Path,
        exclude: Option<&RangeInclusive<u32>>,
        keep_only: Option<&RangeInclusive<u32>>,
    ) -> Result<Self> {
        let bad = |path: &Path, reason: String| Error::BadImage {
            path: path.to_path_buf(),
            reason,
        };
        let clear = numbered(&dir.join("Clear"), "_indoor_GT")?;
        let hazy = numbered(&dir.join("Hazed"), "_indoor_hazy")?;
        for (n, p) in &clear {
            if !hazy.contains_key(n) {
                return Err(bad(
                    p,
                    format!(
                        "no hazy partner {n}_indoor_hazy.jpg (or .png) in {}",
                        dir.join("Hazed").display()
                    ),
                ));
            }
        }
        for (n, p) in &hazy {
            if !clear.contains_key(n) {
                return Err(bad(
                    p,
                    format!(
                        "no clear partner {n}_indoor_GT.jpg (or .png) in {}",
                        dir.join("Clear").display()
                    ),
                ));
            }
        }
        let mut boxes = vessel_boxes(dir)?;
        if let Some(n) = boxes.keys().find(|n| !clear.contains_key(n)) {
            return Err(Error::InvalidInput(format!(
                "{}: a box for frame {n}, which has no pair",
                dir.join("boxes.csv").display()
            )));
        }
        let wanted = |n: &u32| {
            exclude.is_none_or(|r| !r.contains(n)) && keep_only.is_none_or(|r| r.contains(n))
        };
        let mut pairs = Vec::new();
        for (n, clear_path) in clear.into_iter().filter(|(n, _)| wanted(n)) {
            let hazy_path = hazy[&n].clone();
            let (c, h) = (load_rgb(&clear_path)?, load_rgb(&hazy_path)?);
            if c.dimensions() != h.dimensions() {
                return Err(bad(
                    &hazy_path,
                    format!(
                        "is {:?}, its clear partner {:?}",
                        h.dimensions(),
                        c.dimensions()
                    ),
                ));
            }
            pairs.push(Pair {
                index: n,
                clear_path,
                hazy_path,
                clear: c,
                hazy: h,
                vessel: boxes.remove(&n),
            });
        }
        if pairs.is_empty() {
            return Err(Error::InvalidInput(format!(
                "{}: no N_indoor_GT.jpg / N_indoor_hazy.jpg pairs in Clear/ and Hazed/",
                dir.display()
            )));
        }
        Ok(PairedDataset { pairs })
    }
}

/// Parses `A-B` (inclusive) or a single `N`.
pub fn parse_range(s: &str) -> Result<RangeInclusive<u32>> {
    let bad = || Error::InvalidInput(format!("`{s}` is not a frame range like 251-275"));
    let (a, b) = s.split_once('-').unwrap_or((s, s));
    let (a, b) = (
        a.trim().parse().map_err(|_| bad())?,
        b.trim().parse().map_err(|_| bad())?,
    );
    if a > b {
        return Err(bad());
    }
    Ok(a..=b)
}
