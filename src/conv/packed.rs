//! The packed convolution's construction, on host slices: weights packed at load time for the
//! CPU's kernel, the Winograd forms, stacking, and reading the weights back. No burn type appears
//! here.

use super::pack::pack_weights;
use super::*;

impl PackedConv {
    /// Packs `weight` (`[c_out][c_in][kh][kw]`, PyTorch's layout, as `shape`) and `bias`
    /// (`c_out` values, or none) for `isa`; `activation` follows the bias.
    pub fn new(
        weight: &[f32],
        shape: [usize; 4],
        bias: Option<&[f32]>,
        stride: usize,
        pad: usize,
        activation: Activation,
        isa: Isa,
    ) -> Result<Self> {
        let [c_out, c_in, kh, kw] = shape;
        if shape.contains(&0) || stride == 0 || weight.len() != shape.iter().product::<usize>() {
            return Err(Error::InvalidInput(format!(
                "convolution weights of shape {shape:?} (stride {stride}) hold {} values",
                weight.len()
            )));
        }
        if let Some(b) = bias.filter(|b| b.len() != c_out) {
            return Err(Error::InvalidInput(format!(
                "a bias of {} values for {c_out} output channels",
                b.len()
            )));
        }
        if !isa.supported() {
            return Err(Error::InvalidInput(format!(
                "this CPU cannot run the {isa:?} kernel"
            )));
        }
        let (mr, _) = kernel::tile(isa);
        let k = c_in * kh * kw;
        let mut padded_bias = vec![0f32; c_out.div_ceil(mr) * mr];
        if let Some(b) = bias {
            padded_bias[..c_out].copy_from_slice(b);
        }
        Ok(PackedConv {
            isa,
            c_out,
            c_in,
            kernel: [kh, kw],
            stride,
            pad,
            activation,
            weights: pack_weights(weight, c_out, k, mr),
            winograd: None,
            form: Winograd::Off,
            bf16: false,
            pairs: std::sync::OnceLock::new(),
            plane_pairs: std::sync::OnceLock::new(),
            amx: std::sync::OnceLock::new(),
            #[cfg(test)]
            amx_emulated: false,
            channel_major: std::sync::OnceLock::new(),
            bias: padded_bias,
        })
    }

    /// Whether Winograd's F(4x4, 3x3) applies: a 3x3 kernel, stride 1, padding 1.
    pub fn winograd_applies(&self) -> bool {
        self.kernel == [3, 3] && self.stride == 1 && self.pad == 1
    }

    /// Adds the Winograd F(4x4, 3x3) form where it applies (unchanged elsewhere, and with
    /// [`Winograd::Off`]).
    pub fn with_winograd(mut self, form: Winograd) -> Self {
        if form == Winograd::Off || !self.winograd_applies() || self.weights.is_empty() {
            return self;
        }
        self.form = form;
        if form == Winograd::Lazy {
            self.winograd = None;
            return self;
        }
        let Some(weight) = self.direct_weights() else {
            return self;
        };
        let (mr, _) = kernel::tile(self.isa);
        self.winograd = Some(winograd::transform_weights(
            &weight, self.c_out, self.c_in, mr,
        ));
        if form == Winograd::Only {
            self.weights = Vec::new();
        }
        self
    }

    /// With [`Operands::Bf16`], every call multiplies in bf16, as calls inside
    /// [`with_products_in`]`(Precision::Bf16, ..)` do: on AVX512_BF16 the direct convolution
    /// rounds its weights and input pixels to bf16 (to nearest, ties to even) as it packs them
    /// into pairs and sums the products in f32; on inputs and weights already rounded to bf16
    /// that is the f32 kernel's output up to the order of its sums. Stride-1 layers larger than
    /// 1x1 with more than 32 input channels run so on channel-pair planes, with no patch panels.
    /// Winograd's form where a call takes it (bf16 in its domain would lose too much), other
    /// kernels, CPUs without AVX512_BF16, and the layers of at most 32 input channels where the
    /// broadcast path takes them compute in f32.
    ///
    /// [`Precision::Bf16`]: crate::precision::Precision::Bf16
    pub fn with_operands(mut self, operands: Operands) -> Self {
        self.bf16 = operands == Operands::Bf16;
        self
    }

    /// Whether this call multiplies in bf16 pairs where it runs direct: a bf16 call on
    /// AVX512_BF16 with the direct weights kept. Asking makes no pairs.
    pub(super) fn pairs_apply(&self) -> bool {
        let bf16 = self.bf16 || crate::cpu::bf16_products();
        bf16 && self.isa == Isa::Avx512 && !self.weights.is_empty() && super::pairs::available()
    }

    /// The direct weights as bf16 pairs where this call multiplies in bf16 and can
    /// ([`PackedConv::with_operands`]): made once, at the first such call.
    pub(super) fn pairs_for_call(&self) -> Option<&[u32]> {
        if !self.pairs_apply() {
            return None;
        }
        let (mr, _) = kernel::tile(self.isa);
        let k = self.c_in * self.kernel[0] * self.kernel[1];
        Some(
            self.pairs
                .get_or_init(|| super::pairs::pack_panels(&self.weights, k, mr)),
        )
    }

    /// The tile unit and weight tiles (from the bf16 `pairs` of [`Self::pairs_for_call`]) of a
    /// bf16 call on the packed pairs: AMX where the CPU has it (the emulation in tests that ask
    /// for it), `None` for the `VDPBF16PS` kernel.
    pub(super) fn amx_for_call<'a>(&'a self, pairs: &'a [u32]) -> Option<super::amx::Weights<'a>> {
        let unit = self.amx_unit()?;
        let kp = (self.c_in * self.kernel[0] * self.kernel[1]).div_ceil(2);
        let tiles = self.amx.get_or_init(|| super::amx::pack_weights(pairs, kp));
        Some(super::amx::Weights { unit, tiles, kp })
    }

    #[cfg(not(test))]
    fn amx_unit(&self) -> Option<super::amx::Unit> {
        super::amx::available().then_some(super::amx::Unit::Hardware)
    }

    #[cfg(test)]
    fn amx_unit(&self) -> Option<super::amx::Unit> {
        use super::amx::{Unit, available};
        if self.amx_emulated {
            return Some(Unit::Emulated);
        }
        available().then_some(Unit::Hardware)
    }

    /// Tests: the AMX tiles of this convolution's bf16 calls on the emulated unit.
    #[cfg(test)]
    pub(super) fn with_emulated_amx(mut self) -> Self {
        self.amx_emulated = true;
        self
    }

    /// The weights in PyTorch's layout (`[c_out][c_in][kh][kw]`, any folded BatchNorm included),
    /// exactly as packed, from the direct form; `None` when only the Winograd form is kept.
    pub fn direct_weights(&self) -> Option<Vec<f32>> {
        if self.weights.is_empty() {
            return None;
        }
        let (mr, _) = kernel::tile(self.isa);
        let k = self.c_in * self.kernel[0] * self.kernel[1];
        // The packing is a permutation: undone exactly.
        let mut weight = vec![0f32; self.c_out * k];
        for (co, row) in weight.chunks_exact_mut(k).enumerate() {
            let panel = &self.weights[(co / mr) * k * mr..][..k * mr];
            for (kk, v) in row.iter_mut().enumerate() {
                *v = panel[kk * mr + co % mr];
            }
        }
        Some(weight)
    }

    /// The weights in PyTorch's layout (any folded BatchNorm included): exactly as packed from
    /// the direct form ([`Self::direct_weights`]), or, where only the Winograd form is kept,
    /// back from it by `G`'s least-squares left inverse, to float rounding.
    pub fn weights(&self) -> Vec<f32> {
        match (self.direct_weights(), &self.winograd) {
            (Some(weight), _) => weight,
            (None, Some(u)) => {
                let (mr, _) = kernel::tile(self.isa);
                winograd::untransform_weights(u, self.c_out, self.c_in, mr)
            }
            (None, None) => {
                unreachable!("a packed convolution keeps the direct or the Winograd form")
            }
        }
    }

    /// The convolutions `parts` as one, their output channels one after the other: the same
    /// input, kernel, stride, padding, activation and kernel ISA, each with its direct weights.
    /// Convolutions that read the same input then read (and pack) it once. `None` when the
    /// parts do not agree.
    pub fn stacked(parts: &[&PackedConv]) -> Option<PackedConv> {
        let first = parts.first()?;
        let same = |p: &&PackedConv| {
            (p.isa, p.c_in, p.kernel, p.stride, p.pad, p.activation)
                == (
                    first.isa,
                    first.c_in,
                    first.kernel,
                    first.stride,
                    first.pad,
                    first.activation,
                )
        };
        if !parts.iter().all(same) {
            return None;
        }
        let mut weight = Vec::new();
        let mut bias = Vec::new();
        for p in parts {
            weight.extend(p.direct_weights()?);
            bias.extend_from_slice(&p.bias[..p.c_out]);
        }
        let [kh, kw] = first.kernel;
        let shape = [bias.len(), first.c_in, kh, kw];
        Self::new(
            &weight,
            shape,
            Some(&bias),
            first.stride,
            first.pad,
            first.activation,
            first.isa,
        )
        .ok()
    }

    /// Whether a call over an `h x w` map takes the Winograd form.
    pub(super) fn takes_winograd(&self, h: usize, w: usize) -> bool {
        let (th, tw) = winograd::tiles(h, w);
        // Measured (BENCHMARKS.md): 1.8x the direct convolution's speed at 25 tiles, even at
        // 12, slower at 9 (a panel of tiles mostly empty).
        match self.form {
            Winograd::Off => false,
            Winograd::Only => true,
            Winograd::Both | Winograd::Lazy => th * tw >= kernel::tile(self.isa).1 / 3,
        }
    }

    /// The kernel the weights are packed for.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Output channels.
    pub fn c_out(&self) -> usize {
        self.c_out
    }

    /// The geometry over an `h x w` input, or an error when the kernel does not fit it.
    pub fn geometry(&self, h: usize, w: usize) -> Result<Geometry> {
        let [kh, kw] = self.kernel;
        let g = Geometry {
            c_in: self.c_in,
            h,
            w,
            kh,
            kw,
            stride: self.stride,
            pad: self.pad,
        };
        if !g.fits() {
            return Err(Error::InvalidInput(format!(
                "a {kh}x{kw} convolution (padding {}) over a {h}x{w} input",
                self.pad
            )));
        }
        Ok(g)
    }
}
