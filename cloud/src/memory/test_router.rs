//! A router test double for unit tests: relevance and features read straight off the pixels
//! of a 4×4 image, so that a bright patch is a candidate where it is.

use crate::memory::router::{EncodedInstruction, Router, RouterError, RouterOutput, propose_regions};

/// Takes 4×4 images only: a cell's relevance is its red channel, its feature `[1, 0]` when its
/// green channel is above 128 and `[0, 1]` otherwise; every instruction but a blank one encodes the same.
pub struct PixelRouter;

impl Router for PixelRouter {
    fn encode_instruction(&self, instruction: &str) -> Result<EncodedInstruction, RouterError> {
        if instruction.trim().is_empty() {
            return Err(RouterError::EmptyInstruction);
        }
        Ok(EncodedInstruction { windows: 1, dim: 2, embeddings: vec![1.0, 0.0] })
    }
    fn route(&self, rgb: &[u8], width: u32, height: u32, _: &EncodedInstruction) -> Result<RouterOutput, RouterError> {
        if (width, height) != (4, 4) {
            return Err(RouterError::WrongSize { got: (width, height), want: 4 });
        }
        let relevance: Vec<f32> = (0..16).map(|k| rgb[k * 3] as f32 / 255.0).collect();
        let features = (0..16).flat_map(|k| if rgb[k * 3 + 1] > 128 { [1.0, 0.0] } else { [0.0, 1.0] }).collect();
        Ok(RouterOutput { grid: 4, dim: 2, features, regions: propose_regions(&relevance, 4, 0.5), relevance })
    }
    fn image_size(&self) -> u32 {
        4
    }
}
