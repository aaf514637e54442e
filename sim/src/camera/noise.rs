//! A RealSense-like depth error model: Gaussian noise growing with the square of depth, a valid
//! range, and no depth at depth discontinuities, as a stereo camera gives.

use crate::rng::Rng;

/// The depth error model, applied to a rendered depth image. Deterministic: the same seed and
/// frame sequence number give the same image.
///
/// In order, from the ideal depth `z` of each pixel (0 = no surface):
/// 1. **edges**: a pixel whose depth differs from one of its four neighbours' by more than
///    `edge_jump_m + edge_jump_ratio · z` (or that borders a pixel with no surface) gets 0, as
///    stereo matching fails where the two views see different surfaces;
/// 2. **range**: `z` outside `[min_range_m, max_range_m]` gets 0;
/// 3. **noise**: the rest get `z + σ(z)·N(0, 1)` with `σ(z) = sigma_coeff_per_m · z²` (a stereo
///    camera's error grows with the square of depth: `z² · subpixel / (f · baseline)`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthNoise {
    /// The seed of the noise (each frame draws from the stream of its sequence number).
    pub seed: u64,
    /// `a` in `σ(z) = a·z²`, per metre.
    pub sigma_coeff_per_m: f64,
    /// The nearest valid depth, metres.
    pub min_range_m: f64,
    /// The farthest valid depth, metres.
    pub max_range_m: f64,
    /// The fixed part of the edge threshold, metres.
    pub edge_jump_m: f64,
    /// The part of the edge threshold proportional to depth.
    pub edge_jump_ratio: f64,
}

impl DepthNoise {
    /// A D435-like model at 640×480: `σ = 0.0015·z²` (2.4 cm at 4 m), valid 0.2–6 m, edges where
    /// neighbours differ by more than 5 cm + 5 % of the depth.
    pub fn d435(seed: u64) -> Self {
        Self {
            seed,
            sigma_coeff_per_m: 0.0015,
            min_range_m: 0.2,
            max_range_m: 6.0,
            edge_jump_m: 0.05,
            edge_jump_ratio: 0.05,
        }
    }

    /// The standard deviation of the error at depth `z_m`.
    pub fn sigma_m(&self, z_m: f64) -> f64 {
        self.sigma_coeff_per_m * z_m * z_m
    }

    pub(super) fn validate(&self) -> Result<(), String> {
        let finite = [
            self.sigma_coeff_per_m,
            self.min_range_m,
            self.max_range_m,
            self.edge_jump_m,
            self.edge_jump_ratio,
        ]
        .iter()
        .all(|v| v.is_finite() && *v >= 0.0);
        if finite && self.max_range_m > self.min_range_m {
            Ok(())
        } else {
            Err(format!("unusable depth noise model {self:?}"))
        }
    }

    /// Applies the model to a row-major `width × height` depth image in place; `sequence` is the
    /// frame's number (the same seed and sequence give the same result).
    pub fn apply(&self, depth_m: &mut [f32], width: usize, height: usize, sequence: u64) {
        let edges = depth_edges(
            depth_m,
            width,
            height,
            self.edge_jump_m,
            self.edge_jump_ratio,
        );
        let mut rng = Rng::stream(self.seed, sequence);
        let mut spare: Option<f64> = None;
        for (d, edge) in depth_m.iter_mut().zip(edges) {
            let z = f64::from(*d);
            if edge || z < self.min_range_m || z > self.max_range_m {
                *d = 0.0;
                continue;
            }
            let n = spare.take().unwrap_or_else(|| {
                let (a, b) = gaussian_pair(&mut rng);
                spare = Some(b);
                a
            });
            *d = (z + self.sigma_m(z) * n).max(0.0) as f32;
        }
    }
}

/// Two independent standard normal numbers (Box–Muller).
fn gaussian_pair(rng: &mut Rng) -> (f64, f64) {
    // 1 - unit() is in (0, 1], so the logarithm is finite.
    let r = (-2.0 * (1.0 - rng.unit()).ln()).sqrt();
    let (s, c) = (std::f64::consts::TAU * rng.unit()).sin_cos();
    (r * c, r * s)
}

/// Marks the depth edges of a row-major `width × height` depth image (0 = no surface): pixels
/// whose depth differs from one of their four neighbours' by more than `jump_m + ratio · z`
/// (`z` the larger of the two), or that have depth and border a pixel without.
pub fn depth_edges(
    depth_m: &[f32],
    width: usize,
    height: usize,
    jump_m: f64,
    ratio: f64,
) -> Vec<bool> {
    let mut edges = vec![false; depth_m.len()];
    let differs = |a: f32, b: f32| {
        let (a, b) = (f64::from(a), f64::from(b));
        if a <= 0.0 || b <= 0.0 {
            return (a > 0.0) != (b > 0.0);
        }
        (a - b).abs() > jump_m + ratio * a.max(b)
    };
    for v in 0..height {
        for u in 0..width {
            let i = v * width + u;
            if u + 1 < width && differs(depth_m[i], depth_m[i + 1]) {
                edges[i] = true;
                edges[i + 1] = true;
            }
            if v + 1 < height && differs(depth_m[i], depth_m[i + width]) {
                edges[i] = true;
                edges[i + width] = true;
            }
        }
    }
    edges
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `w × h` image: a slanted plane `z = 1 + 0.001·u` with a step to 3 m on the right third
    /// and no surface in the bottom row.
    fn image(w: usize, h: usize) -> Vec<f32> {
        let mut d = vec![0.0f32; w * h];
        for v in 0..h - 1 {
            for u in 0..w {
                d[v * w + u] = if u >= 2 * w / 3 {
                    3.0
                } else {
                    1.0 + 0.001 * u as f32
                };
            }
        }
        d
    }

    #[test]
    fn edges_are_the_step_and_the_border_of_missing_depth_only() {
        let (w, h) = (30, 10);
        let d = image(w, h);
        let e = depth_edges(&d, w, h, 0.05, 0.05);
        for v in 0..h {
            for u in 0..w {
                // the step between columns 19 and 20, and the row without depth with the row
                // above it (both sides of a discontinuity are marked)
                let expected = u == 19 || u == 20 || v >= h - 2;
                assert_eq!(e[v * w + u], expected, "pixel ({u}, {v})");
            }
        }
    }

    #[test]
    fn noise_is_deterministic_per_seed_and_frame() {
        let (w, h) = (40, 30);
        let model = DepthNoise::d435(7);
        let run = |model: &DepthNoise, seq| {
            let mut d = image(w, h);
            model.apply(&mut d, w, h, seq);
            d
        };
        assert_eq!(run(&model, 3), run(&model, 3));
        assert_ne!(run(&model, 3), run(&model, 4));
        assert_ne!(run(&model, 3), run(&DepthNoise::d435(8), 3));
    }

    #[test]
    fn out_of_range_depth_is_zero() {
        let (w, h) = (8, 1);
        let mut d = vec![0.1f32, 0.19, 0.21, 1.0, 5.9, 6.1, 10.0, 2.0];
        // no edges: a huge threshold, so only the range applies
        let model = DepthNoise {
            edge_jump_m: 100.0,
            ..DepthNoise::d435(1)
        };
        model.apply(&mut d, w, h, 0);
        let valid: Vec<bool> = d.iter().map(|&z| z > 0.0).collect();
        assert_eq!(
            valid,
            [false, false, true, true, true, false, false, true],
            "{d:?}"
        );
    }

    #[test]
    fn the_error_has_zero_mean_and_grows_with_the_square_of_depth() {
        let model = DepthNoise {
            edge_jump_m: 100.0,
            ..DepthNoise::d435(11)
        };
        let n = 200_000;
        for z in [1.0f64, 2.0, 4.0] {
            let mut d = vec![z as f32; n];
            model.apply(&mut d, n, 1, 5);
            let errors: Vec<f64> = d.iter().map(|&x| f64::from(x) - z).collect();
            let mean = errors.iter().sum::<f64>() / n as f64;
            let std = (errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
            let sigma = model.sigma_m(z);
            assert!(
                mean.abs() < 4.0 * sigma / (n as f64).sqrt() + 1e-6,
                "z {z}: mean {mean}"
            );
            assert!(
                (std / sigma - 1.0).abs() < 0.02,
                "z {z}: std {std}, sigma {sigma}"
            );
        }
    }
}
