//! pix2pix's image pool of past fakes for the discriminator.

use burn::tensor::Tensor;

use crate::rng::Rng;

/// pix2pix's image pool: once full, half the time the discriminator sees an older fake.
#[derive(Debug)]
pub struct ImagePool {
    capacity: usize,
    pub(super) images: Vec<Tensor<4>>,
}

impl ImagePool {
    /// A pool of `capacity` fakes (0 disables it).
    pub fn new(capacity: usize) -> Self {
        ImagePool {
            capacity,
            images: Vec::new(),
        }
    }

    /// Stores `fake` (detached) and returns it or, with probability 0.5 once full, an older
    /// one it replaces.
    pub fn query(&mut self, fake: Tensor<4>, rng: &mut Rng) -> Tensor<4> {
        let fake = fake.detach();
        if self.capacity == 0 {
            return fake;
        }
        if self.images.len() < self.capacity {
            self.images.push(fake.clone());
            return fake;
        }
        if rng.unit() > 0.5 {
            let i = rng.below(self.capacity);
            std::mem::replace(&mut self.images[i], fake)
        } else {
            fake
        }
    }
}
