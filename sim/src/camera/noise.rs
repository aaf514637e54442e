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

    /// The D435-like model for an image `width_px` wide with the same field of view: a stereo
    /// camera's error is a fixed fraction of a pixel of disparity, so `a` grows as the pixels get
    /// larger (`a = 0.0015 · 640 / width`; 0.003 at 320×240).
    pub fn d435_at(seed: u64, width_px: u32) -> Self {
        Self {
            sigma_coeff_per_m: 0.0015 * 640.0 / f64::from(width_px.max(1)),
            ..Self::d435(seed)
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
        let normals = normal_table();
        let mut rng = Rng::stream(self.seed, sequence);
        let (mut bits, mut left) = (0u64, 0u32);
        for (d, edge) in depth_m.iter_mut().zip(edges) {
            let z = f64::from(*d);
            if edge || z < self.min_range_m || z > self.max_range_m {
                *d = 0.0;
                continue;
            }
            if left == 0 {
                (bits, left) = (rng.next_u64(), 4);
            }
            let n = f64::from(normals[(bits & 0xFFFF) as usize]);
            (bits, left) = (bits >> 16, left - 1);
            *d = (z + self.sigma_m(z) * n).max(0.0) as f32;
        }
    }
}

/// The standard normal distribution's quantiles at the centres of 65536 equal-probability
/// bins: indexing it with 16 uniform random bits draws a normal number (to within its bin,
/// tails beyond ±4.3σ cut), four per 64-bit draw, far cheaper than Box–Muller per pixel.
fn normal_table() -> &'static [f32] {
    static TABLE: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        (0..1u32 << 16)
            .map(|i| inverse_normal_cdf((f64::from(i) + 0.5) / 65536.0) as f32)
            .collect()
    })
}

/// The standard normal quantile function (Acklam's rational approximation, relative error
/// below 1.2e-9), for `p` in (0, 1).
fn inverse_normal_cdf(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    const LOW: f64 = 0.024_25;
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - LOW {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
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
    fn the_normal_table_is_the_standard_normal() {
        assert!(inverse_normal_cdf(0.5).abs() < 1e-12);
        assert!((inverse_normal_cdf(0.975) - 1.959_963_984_540_054).abs() < 1e-8);
        assert!((inverse_normal_cdf(0.001) + 3.090_232_306_167_813).abs() < 1e-8);
        let t = normal_table();
        let n = t.len() as f64;
        let mean = t.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
        let var = t.iter().map(|&x| f64::from(x).powi(2)).sum::<f64>() / n;
        assert!(
            mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-3,
            "{mean} {var}"
        );
        assert!(t.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn the_d435_error_scales_with_the_pixel_size() {
        assert_eq!(DepthNoise::d435_at(1, 640), DepthNoise::d435(1));
        let half = DepthNoise::d435_at(1, 320);
        assert!((half.sigma_m(2.0) - 2.0 * DepthNoise::d435(1).sigma_m(2.0)).abs() < 1e-15);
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
