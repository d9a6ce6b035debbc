//! The tile instructions in plain Rust, for tests of the tile kernel's layout on any CPU and
//! the hardware's check at detection.

use super::{TileConfig, Tiles};

/// The tile instructions in plain Rust, as the architecture defines them (Intel SDM, `TDPBF16PS`:
/// each pair's two products added to the sum one after the other, rounded to nearest; the
/// shapes' rules as faults, here panics).
pub(super) struct Emulated {
    cfg: Option<TileConfig>,
    tiles: [[u8; 1024]; 8],
}

impl Default for Emulated {
    fn default() -> Self {
        Emulated {
            cfg: None,
            tiles: [[0; 1024]; 8],
        }
    }
}

impl Emulated {
    /// Whether a configuration is loaded (between `LDTILECFG` and `TILERELEASE`).
    #[cfg(test)]
    pub(super) fn configured(&self) -> bool {
        self.cfg.is_some()
    }

    fn shape(&self, t: u8) -> (usize, usize) {
        let cfg = self
            .cfg
            .as_ref()
            .expect("tile instruction before LDTILECFG");
        let (rows, colsb) = (
            cfg.rows[t as usize] as usize,
            cfg.colsb[t as usize] as usize,
        );
        assert!(rows > 0 && colsb > 0, "tile {t} is not configured");
        (rows, colsb)
    }

    fn f32_at(&self, t: u8, row: usize, col: usize) -> f32 {
        let at = row * 64 + 4 * col;
        f32::from_le_bytes(self.tiles[t as usize][at..at + 4].try_into().unwrap())
    }

    fn bf16_at(&self, t: u8, row: usize, i: usize) -> f32 {
        let at = row * 64 + 2 * i;
        let bits = u16::from_le_bytes(self.tiles[t as usize][at..at + 2].try_into().unwrap());
        f32::from_bits(u32::from(bits) << 16)
    }
}

impl Tiles for Emulated {
    unsafe fn configure(&mut self, cfg: &TileConfig) {
        assert_eq!(cfg.palette, 1, "palette 1 is the only one with tiles");
        assert!(cfg.reserved.iter().all(|&b| b == 0) && cfg.start_row == 0);
        for t in 0..16 {
            let (rows, colsb) = (cfg.rows[t] as usize, cfg.colsb[t] as usize);
            assert!(
                t < 8 || (rows == 0 && colsb == 0),
                "palette 1 has eight tiles"
            );
            assert!(
                rows <= 16 && colsb <= 64 && colsb % 4 == 0,
                "tile {t}: {rows} x {colsb}"
            );
            assert_eq!(rows == 0, colsb == 0, "tile {t}: {rows} x {colsb}");
        }
        self.cfg = Some(*cfg);
        self.tiles = [[0; 1024]; 8];
    }

    unsafe fn load(&mut self, t: u8, p: *const u8, stride: usize) {
        let (rows, colsb) = self.shape(t);
        for r in 0..rows {
            // SAFETY: the caller's contract.
            let src = unsafe { std::slice::from_raw_parts(p.add(r * stride), colsb) };
            self.tiles[t as usize][r * 64..][..colsb].copy_from_slice(src);
        }
    }

    unsafe fn store(&mut self, t: u8, p: *mut u8, stride: usize) {
        let (rows, colsb) = self.shape(t);
        for r in 0..rows {
            let src = &self.tiles[t as usize][r * 64..][..colsb];
            // SAFETY: the caller's contract.
            unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), p.add(r * stride), colsb) };
        }
    }

    unsafe fn dot(&mut self, c: u8, a: u8, b: u8) {
        let ((m, n4), (ma, k4), (kb, nb4)) = (self.shape(c), self.shape(a), self.shape(b));
        assert!(c != a && c != b && a != b, "TDPBF16PS takes three tiles");
        assert_eq!(m, ma, "C and A rows");
        assert_eq!(n4, nb4, "C and B bytes per row");
        assert_eq!(k4, 4 * kb, "A's pairs per row and B's rows");
        for row in 0..m {
            for col in 0..n4 / 4 {
                let mut sum = self.f32_at(c, row, col);
                for k in 0..kb {
                    sum += self.bf16_at(a, row, 2 * k) * self.bf16_at(b, k, 2 * col);
                    sum += self.bf16_at(a, row, 2 * k + 1) * self.bf16_at(b, k, 2 * col + 1);
                }
                let at = row * 64 + 4 * col;
                self.tiles[c as usize][at..at + 4].copy_from_slice(&sum.to_le_bytes());
            }
        }
    }

    unsafe fn release(&mut self) {
        self.cfg = None;
    }
}
