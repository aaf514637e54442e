//! Tests of TSDF integration on synthetic scenes with exact depth.

use gta_proto::map::{BLOCK_VOXELS, Block, MapParams, VoxelMap};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;

use super::{
    CameraIntrinsics, DepthFrame, DepthImage, IntegrateError, IntegratorConfig, ObservationWeight,
    SignedDistance, TsdfIntegrator,
};

const VOXEL: f32 = 0.05;
const TRUNC: f32 = 0.15;

fn map() -> VoxelMap {
    VoxelMap::new(MapParams::new(VOXEL, TRUNC).unwrap())
}

fn intrinsics(width: u32, height: u32) -> CameraIntrinsics {
    CameraIntrinsics {
        width,
        height,
        fx: 0.6 * f64::from(width),
        fy: 0.6 * f64::from(width),
        cx: f64::from(width) / 2.0 - 0.5,
        cy: f64::from(height) / 2.0 - 0.5,
    }
}

/// A camera at `eye` looking at `target`, world z up (optical frame: x right, y down, z
/// forward).
fn look_at(eye: [f64; 3], target: [f64; 3]) -> Isometry3<f64> {
    let eye = Point3::from(eye);
    let fwd = (Point3::from(target) - eye).normalize();
    let right = fwd.cross(&Vector3::z()).normalize();
    let down = fwd.cross(&right);
    let rot = nalgebra::Rotation3::from_basis_unchecked(&[right, down, fwd]);
    Isometry3::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// A plane `n·p = c` (unit `n`).
#[derive(Clone, Copy)]
struct Plane {
    n: Vector3<f64>,
    c: f64,
}

/// Z-depth image of the nearest of `planes` (0 where no plane is hit in front).
fn render(k: &CameraIntrinsics, pose: &Isometry3<f64>, planes: &[Plane]) -> Vec<f32> {
    let o = pose.translation.vector;
    let mut depth = vec![0f32; k.pixel_count()];
    for v in 0..k.height {
        for u in 0..k.width {
            let ray_c = Vector3::new(
                (f64::from(u) - k.cx) / k.fx,
                (f64::from(v) - k.cy) / k.fy,
                1.0,
            );
            let ray = pose.rotation * ray_c; // z-depth parameter: p = o + t·ray, z_cam = t
            let best = planes
                .iter()
                .filter_map(|pl| {
                    let den = pl.n.dot(&ray);
                    (den.abs() > 1e-12).then(|| (pl.c - pl.n.dot(&o)) / den)
                })
                .filter(|&t| t > 0.0)
                .fold(f64::INFINITY, f64::min);
            if best.is_finite() {
                depth[(v * k.width + u) as usize] = best as f32;
            }
        }
    }
    depth
}

fn frame(k: CameraIntrinsics, pose: Isometry3<f64>, depth: &[f32]) -> DepthFrame<'_> {
    DepthFrame {
        intrinsics: k,
        world_from_camera: pose,
        depth: DepthImage::F32(depth),
        color: None,
    }
}

fn integrator(config: IntegratorConfig) -> TsdfIntegrator {
    TsdfIntegrator::new(config).unwrap()
}

fn one_thread() -> IntegratorConfig {
    IntegratorConfig {
        threads: 1,
        ..IntegratorConfig::default()
    }
}

/// Every voxel with its world centre, block by block in key order.
fn observed_voxels(map: &VoxelMap) -> Vec<ObservedVoxel> {
    let mut out = Vec::new();
    for key in map.sorted_keys() {
        let block = map.block(key).unwrap();
        let o = key.origin_voxel();
        for n in 0..BLOCK_VOXELS {
            if block.weight[n] > 0.0 {
                let [x, y, z] = Block::coords(n);
                let g = [o[0] + x as i32, o[1] + y as i32, o[2] + z as i32];
                out.push((g, block.tsdf[n], block.weight[n], block.color[n]));
            }
        }
    }
    out
}

/// What one observation of a voxel should be.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Expected {
    /// Updated with this value, inside the band `|d − z| <= trunc` its pixel allocates.
    InBand(f32),
    /// Updated with this value if its block is allocated (free space in front of the band).
    Value(f32),
    /// Not updated.
    Skipped,
    /// Within rounding of a decision boundary (pixel edge, truncation): f32 and f64 may differ.
    Borderline,
}

/// What one observation of the voxel at `g` should be, computed independently of the
/// integrator (in f64): the plane depth at the voxel's rounded pixel, the projective difference,
/// scaled along the ray for [`SignedDistance::AlongRay`], clamped.
fn expected_observation(
    k: &CameraIntrinsics,
    pose: &Isometry3<f64>,
    depth: &[f32],
    g: [i32; 3],
    distance: SignedDistance,
) -> Expected {
    let p = MapParams::new(VOXEL, TRUNC).unwrap().voxel_center(g);
    let pc = pose.inverse_transform_point(&Point3::new(p[0], p[1], p[2]));
    if pc.z <= 1e-3 {
        return Expected::Skipped;
    }
    let (u, v) = (k.fx * pc.x / pc.z + k.cx, k.fy * pc.y / pc.z + k.cy);
    let near_half = |x: f64| ((x - x.floor()) - 0.5).abs() < 1e-3;
    if near_half(u) || near_half(v) {
        return Expected::Borderline;
    }
    let (ui, vi) = (u.round(), v.round());
    if ui < 0.0 || vi < 0.0 || ui >= f64::from(k.width) || vi >= f64::from(k.height) {
        return Expected::Skipped;
    }
    let d = f64::from(depth[(vi as u32 * k.width + ui as u32) as usize]);
    if !(0.1..=5.0).contains(&d) {
        return Expected::Skipped;
    }
    let scale = match distance {
        SignedDistance::AlongRay => {
            let (xn, yn) = ((u - k.cx) / k.fx, (v - k.cy) / k.fy);
            (1.0 + xn * xn + yn * yn).sqrt()
        }
        SignedDistance::ZDepth => 1.0,
    };
    let sdf = (d - pc.z) * scale;
    let trunc = f64::from(TRUNC);
    if (sdf + trunc).abs() < 1e-5 || (d - pc.z - trunc).abs() < 1e-5 {
        Expected::Borderline
    } else if d - pc.z <= trunc && sdf >= -trunc {
        Expected::InBand(sdf.min(trunc) as f32)
    } else if sdf >= -trunc {
        Expected::Value(sdf.min(trunc) as f32)
    } else {
        Expected::Skipped
    }
}

fn wall_scene() -> (CameraIntrinsics, Isometry3<f64>, Vec<Plane>) {
    let k = intrinsics(64, 48);
    let pose = look_at([0.31, 0.17, 1.02], [3.0, 0.9, 0.6]);
    let planes = vec![
        // a wall at x = 2.5, seen obliquely, and a floor
        Plane {
            n: Vector3::new(1.0, 0.0, 0.0),
            c: 2.5,
        },
        Plane {
            n: Vector3::new(0.0, 0.0, 1.0),
            c: 0.0,
        },
        // a tilted plane in front of part of the wall (a box face)
        Plane {
            n: Vector3::new(0.8, 0.6, 0.0),
            c: 0.8 * 2.1 + 0.6 * 1.2,
        },
    ];
    (k, pose, planes)
}

#[test]
fn single_observation_matches_the_analytic_projective_distance() {
    let (k, pose, planes) = wall_scene();
    let depth = render(&k, &pose, &planes);
    for distance in [SignedDistance::AlongRay, SignedDistance::ZDepth] {
        let mut m = map();
        let mut integ = integrator(IntegratorConfig {
            distance,
            ..one_thread()
        });
        let stats = integ.integrate(&mut m, &frame(k, pose, &depth)).unwrap();
        assert!(stats.voxels_updated > 1000, "{stats:?}");
        let mut checked = 0;
        for (g, tsdf, weight, _) in observed_voxels(&m) {
            assert_eq!(weight, 1.0);
            match expected_observation(&k, &pose, &depth, g, distance) {
                Expected::Value(want) | Expected::InBand(want) => assert!(
                    (tsdf - want).abs() < 2e-4,
                    "{distance:?} voxel {g:?}: tsdf {tsdf}, expected {want}"
                ),
                Expected::Skipped => panic!("{distance:?} voxel {g:?} updated, not observable"),
                Expected::Borderline => {}
            }
            checked += 1;
        }
        assert_eq!(checked as u64, stats.voxels_updated);
    }
}

#[test]
fn every_observable_voxel_is_updated() {
    // Completeness of the allocation: every voxel that some pixel's band reaches is updated,
    // for the automatic tile size and for tiles of every pixel.
    let (k, pose, planes) = wall_scene();
    let depth = render(&k, &pose, &planes);
    for tile in [0, 1, 3, 16] {
        let mut m = map();
        let mut integ = integrator(IntegratorConfig {
            allocation_tile_px: tile,
            ..one_thread()
        });
        integ.integrate(&mut m, &frame(k, pose, &depth)).unwrap();
        let observed: std::collections::HashSet<[i32; 3]> =
            observed_voxels(&m).into_iter().map(|v| v.0).collect();
        // scan a box around everything the camera sees
        let (mut in_band, mut free, mut borderline) = (0, 0, 0);
        for x in -2..60 {
            for y in -50..60 {
                for z in -4..54 {
                    let g = [x, y, z];
                    match expected_observation(&k, &pose, &depth, g, SignedDistance::AlongRay) {
                        Expected::InBand(_) => {
                            in_band += 1;
                            assert!(observed.contains(&g), "tile {tile}: voxel {g:?} missed");
                        }
                        Expected::Value(_) => free += usize::from(observed.contains(&g)),
                        Expected::Borderline => borderline += usize::from(observed.contains(&g)),
                        Expected::Skipped => {
                            assert!(!observed.contains(&g), "tile {tile}: voxel {g:?} updated");
                        }
                    }
                }
            }
        }
        assert!(in_band > 1000);
        assert_eq!(observed.len(), in_band + free + borderline, "tile {tile}");
    }
}

#[test]
fn zero_crossing_lies_on_the_plane() {
    // Camera straight in front of a wall at 2 m; along the optical axis the surface sits where
    // the interpolated distance crosses zero.
    let k = intrinsics(80, 60);
    let pose = look_at([0.0, 0.0, 1.0], [1.0, 0.0, 1.0]);
    let wall = Plane {
        n: Vector3::new(1.0, 0.0, 0.0),
        c: 2.013,
    };
    let depth = render(&k, &pose, &[wall]);
    let mut m = map();
    integrator(one_thread())
        .integrate(&mut m, &frame(k, pose, &depth))
        .unwrap();
    // voxels along x through (y, z) = (0.025, 1.025)
    let sdf = |gx: i32| m.voxel([gx, 0, 20]).map(|v| v.tsdf).unwrap();
    let gx = (35..45)
        .find(|&gx| sdf(gx) >= 0.0 && sdf(gx + 1) < 0.0)
        .unwrap();
    let (a, b) = (sdf(gx), sdf(gx + 1));
    let x = (f64::from(gx) + 0.5 + f64::from(a) / f64::from(a - b)) * f64::from(VOXEL);
    assert!((x - 2.013).abs() < 1e-3, "zero crossing at {x}");
}

#[test]
fn running_average_and_weight_cap() {
    let k = intrinsics(32, 24);
    let pose = look_at([0.0, 0.0, 1.0], [1.0, 0.0, 1.0]);
    let near = render(
        &k,
        &pose,
        &[Plane {
            n: Vector3::x(),
            c: 2.0,
        }],
    );
    let far = render(
        &k,
        &pose,
        &[Plane {
            n: Vector3::x(),
            c: 2.04,
        }],
    );
    let mut m = map();
    let mut integ = integrator(IntegratorConfig {
        max_weight: 3.0,
        distance: SignedDistance::ZDepth,
        ..one_thread()
    });
    integ.integrate(&mut m, &frame(k, pose, &near)).unwrap();
    integ.integrate(&mut m, &frame(k, pose, &far)).unwrap();
    // voxel centre x = 1.975: observed 0.025 then 0.065 -> mean 0.045
    let v = m.voxel([39, 0, 20]).unwrap();
    assert!((v.tsdf - 0.045).abs() < 1e-5, "{v:?}");
    assert_eq!(v.weight, 2.0);
    for _ in 0..5 {
        integ.integrate(&mut m, &frame(k, pose, &far)).unwrap();
    }
    let v = m.voxel([39, 0, 20]).unwrap();
    assert_eq!(v.weight, 3.0);
    assert!(v.tsdf > 0.045 && v.tsdf < 0.065 + 1e-6, "{v:?}");
    assert_eq!(m.version(), 7);
}

#[test]
fn falling_weight_follows_inverse_square_depth() {
    let k = intrinsics(32, 24);
    let pose = look_at([0.0, 0.0, 1.0], [1.0, 0.0, 1.0]);
    let depth = render(
        &k,
        &pose,
        &[Plane {
            n: Vector3::x(),
            c: 3.0,
        }],
    );
    let mut m = map();
    let mut integ = integrator(IntegratorConfig {
        weighting: ObservationWeight::FallingWithDepth {
            reference_depth_m: 1.5,
        },
        ..one_thread()
    });
    integ.integrate(&mut m, &frame(k, pose, &depth)).unwrap();
    let v = m.voxel([59, 0, 20]).unwrap();
    assert!((v.weight - 0.25).abs() < 1e-6, "{v:?}");
}

#[test]
fn color_is_fused_near_the_surface_only() {
    let k = intrinsics(32, 24);
    let pose = look_at([0.0, 0.0, 1.0], [1.0, 0.0, 1.0]);
    let depth = render(
        &k,
        &pose,
        &[Plane {
            n: Vector3::x(),
            c: 2.0,
        }],
    );
    let red: Vec<u8> = (0..k.pixel_count()).flat_map(|_| [200, 10, 10]).collect();
    let blue: Vec<u8> = (0..k.pixel_count()).flat_map(|_| [0, 0, 100]).collect();
    let mut m = map();
    let mut integ = integrator(one_thread());
    for color in [&red, &blue] {
        let f = DepthFrame {
            color: Some(color),
            ..frame(k, pose, &depth)
        };
        integ.integrate(&mut m, &f).unwrap();
    }
    // near the wall: the average of red and blue; far in front (carved): never coloured
    assert_eq!(m.voxel([39, 0, 20]).unwrap().color, [100, 5, 55]);
    let free = m.voxel([33, 0, 20]).unwrap();
    assert!(free.weight > 0.0 && free.tsdf == TRUNC);
    assert_eq!(free.color, [0, 0, 0]);
}

#[test]
fn u16_and_f32_depth_agree() {
    let (k, pose, planes) = wall_scene();
    let depth = render(&k, &pose, &planes);
    let mm: Vec<u16> = depth.iter().map(|&d| (d * 1000.0).round() as u16).collect();
    let metres: Vec<f32> = mm.iter().map(|&r| f32::from(r) * 0.001).collect();
    let mut a = map();
    let mut b = map();
    let mut integ = integrator(one_thread());
    integ.integrate(&mut a, &frame(k, pose, &metres)).unwrap();
    let f = DepthFrame {
        depth: DepthImage::U16 {
            data: &mm,
            metres_per_unit: 0.001,
        },
        ..frame(k, pose, &metres)
    };
    integ.integrate(&mut b, &f).unwrap();
    assert_same_voxels(&observed_voxels(&a), &observed_voxels(&b));
}

/// A few frames of a small room from a turning camera.
fn room_frames() -> Vec<(CameraIntrinsics, Isometry3<f64>, Vec<f32>)> {
    let k = intrinsics(96, 72);
    let planes = [
        (Vector3::x(), 0.0),
        (Vector3::x(), 4.0),
        (Vector3::y(), 0.0),
        (Vector3::y(), 3.0),
        (Vector3::z(), 0.0),
        (Vector3::z(), 2.4),
        (Vector3::new(0.6, 0.8, 0.0), 0.6 * 2.5 + 0.8 * 1.9),
    ]
    .map(|(n, c)| Plane { n, c });
    (0..6)
        .map(|i| {
            let a = f64::from(i) * 1.1;
            let eye = [1.5 + 0.1 * f64::from(i), 1.2, 1.1];
            let pose = look_at(eye, [eye[0] + a.cos(), eye[1] + a.sin(), 0.8]);
            let depth = render(&k, &pose, &planes);
            (k, pose, depth)
        })
        .collect()
}

fn integrate_all(config: IntegratorConfig) -> VoxelMap {
    integrate_all_with(config, true)
}

fn integrate_all_with(config: IntegratorConfig, wide_vectors: bool) -> VoxelMap {
    let mut m = map();
    let mut integ = integrator(config);
    integ.set_wide_vectors(wide_vectors);
    for (k, pose, depth) in room_frames() {
        integ.integrate(&mut m, &frame(k, pose, &depth)).unwrap();
    }
    m
}

#[test]
fn result_does_not_depend_on_thread_count() {
    let one = integrate_all(one_thread());
    let two = integrate_all(IntegratorConfig {
        threads: 2,
        ..IntegratorConfig::default()
    });
    assert_bit_identical(&one, &two);
}

#[test]
fn wide_vector_kernel_gives_bit_identical_maps() {
    // On a CPU without AVX2 both runs use the portable kernel and the test proves nothing more
    // than determinism; CI machines here have AVX2.
    let wide = integrate_all_with(one_thread(), true);
    let portable = integrate_all_with(one_thread(), false);
    assert_bit_identical(&wide, &portable);
}

fn assert_bit_identical(one: &VoxelMap, two: &VoxelMap) {
    assert_eq!(one.sorted_keys(), two.sorted_keys());
    assert!(one.block_count() > 50);
    for key in one.sorted_keys() {
        let (a, b) = (one.block(key).unwrap(), two.block(key).unwrap());
        let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a.tsdf), bits(&b.tsdf), "{key:?}");
        assert_eq!(bits(&a.weight), bits(&b.weight), "{key:?}");
        assert_eq!(a.color, b.color, "{key:?}");
    }
}

#[test]
fn allocation_tile_size_changes_no_voxel_near_the_surface() {
    // The tile size only changes which free-space voxels in front of the band share an
    // allocated block; every voxel with a distance below the truncation is the same.
    let near = |m: &VoxelMap| {
        observed_voxels(m)
            .into_iter()
            .filter(|v| v.1 < TRUNC)
            .collect::<Vec<_>>()
    };
    for (k, pose, depth) in room_frames() {
        let maps = [0, 1, 5].map(|tile| {
            let mut m = map();
            integrator(IntegratorConfig {
                allocation_tile_px: tile,
                ..one_thread()
            })
            .integrate(&mut m, &frame(k, pose, &depth))
            .unwrap();
            m
        });
        let reference = near(&maps[1]);
        assert!(reference.len() > 1000);
        assert_same_voxels(&near(&maps[0]), &reference);
        assert_same_voxels(&near(&maps[2]), &reference);
    }
}

type ObservedVoxel = ([i32; 3], f32, f32, [u8; 3]);

fn assert_same_voxels(a: &[ObservedVoxel], b: &[ObservedVoxel]) {
    let sa: std::collections::HashMap<_, _> = a.iter().map(|v| (v.0, v)).collect();
    let sb: std::collections::HashMap<_, _> = b.iter().map(|v| (v.0, v)).collect();
    let only_a: Vec<_> = a
        .iter()
        .filter(|v| !sb.contains_key(&v.0))
        .take(5)
        .collect();
    let only_b: Vec<_> = b
        .iter()
        .filter(|v| !sa.contains_key(&v.0))
        .take(5)
        .collect();
    let differ: Vec<_> = a
        .iter()
        .filter(|v| sb.get(&v.0).is_some_and(|w| *w != *v))
        .take(5)
        .collect();
    assert!(
        only_a.is_empty() && only_b.is_empty() && differ.is_empty(),
        "{} vs {} voxels; only in first {only_a:?}, only in second {only_b:?}, differ {differ:?}",
        a.len(),
        b.len()
    );
}

#[test]
fn version_advances_per_frame_and_visited_blocks_are_dirty() {
    let frames = room_frames();
    let mut m = map();
    let mut integ = integrator(one_thread());
    for (i, (k, pose, depth)) in frames.iter().enumerate() {
        let stats = integ.integrate(&mut m, &frame(*k, *pose, depth)).unwrap();
        assert_eq!(m.version(), i as u64 + 1);
        assert_eq!(stats.map_version, m.version());
        let stamped = (0..m.block_count())
            .filter(|&s| m.changed_in(s) == Some(m.version()))
            .count() as u64;
        // stamped: the visited blocks already in the map and the new ones that got data
        assert!(
            stats.blocks_updated <= stamped && stamped <= stats.blocks_visited,
            "{stats:?}"
        );
        assert!(stats.blocks_allocated <= stats.blocks_updated);
        assert_eq!(
            stats.valid_pixels,
            depth.iter().filter(|d| (0.1..=5.0).contains(*d)).count() as u64
        );
    }
}

fn assert_refused(result: Result<super::IntegrationStats, IntegrateError>, field: &str) {
    let err = result.expect_err("frame accepted");
    assert!(err.to_string().contains(field), "{field}: {err}");
}

#[test]
fn bad_frames_are_refused_naming_the_field_and_leave_the_map_alone() {
    let (k, pose, planes) = wall_scene();
    let depth = render(&k, &pose, &planes);
    let color = vec![7u8; 3 * k.pixel_count()];
    let mut m = map();
    let mut integ = integrator(one_thread());
    integ.integrate(&mut m, &frame(k, pose, &depth)).unwrap();
    let (version, blocks) = (m.version(), m.block_count());
    let short = &depth[1..];
    let good = DepthFrame {
        color: Some(&color),
        ..frame(k, pose, &depth)
    };
    let cases: Vec<(DepthFrame<'_>, &str)> = vec![
        (
            DepthFrame {
                depth: DepthImage::F32(short),
                ..good
            },
            "depth",
        ),
        (
            DepthFrame {
                color: Some(&color[3..]),
                ..good
            },
            "color",
        ),
        (
            DepthFrame {
                intrinsics: CameraIntrinsics { fx: 0.0, ..k },
                ..good
            },
            "intrinsics.fx",
        ),
        (
            DepthFrame {
                intrinsics: CameraIntrinsics { fy: f64::NAN, ..k },
                ..good
            },
            "intrinsics.fy",
        ),
        (
            DepthFrame {
                intrinsics: CameraIntrinsics {
                    cx: f64::INFINITY,
                    ..k
                },
                ..good
            },
            "intrinsics.cx",
        ),
        (
            DepthFrame {
                intrinsics: CameraIntrinsics { cy: f64::NAN, ..k },
                ..good
            },
            "intrinsics.cy",
        ),
        (
            DepthFrame {
                intrinsics: CameraIntrinsics { width: 0, ..k },
                ..good
            },
            "intrinsics.width",
        ),
        (
            DepthFrame {
                world_from_camera: Isometry3::from_parts(
                    Translation3::new(f64::NAN, 0.0, 0.0),
                    pose.rotation,
                ),
                ..good
            },
            "world_from_camera.translation",
        ),
        (
            DepthFrame {
                world_from_camera: Isometry3::from_parts(
                    pose.translation,
                    UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(
                        f64::NAN,
                        0.0,
                        0.0,
                        0.0,
                    )),
                ),
                ..good
            },
            "world_from_camera.rotation",
        ),
        (
            DepthFrame {
                world_from_camera: Isometry3::from_parts(
                    Translation3::new(1e9, 0.0, 0.0),
                    pose.rotation,
                ),
                ..good
            },
            "world_from_camera.translation",
        ),
    ];
    for (f, field) in cases {
        assert_refused(integ.integrate(&mut m, &f), field);
        assert_eq!((m.version(), m.block_count()), (version, blocks), "{field}");
    }
    let mm = vec![1000u16; k.pixel_count()];
    let f = DepthFrame {
        depth: DepthImage::U16 {
            data: &mm,
            metres_per_unit: -1.0,
        },
        ..good
    };
    assert_refused(integ.integrate(&mut m, &f), "depth.metres_per_unit");
    assert_eq!((m.version(), m.block_count()), (version, blocks));
}

#[test]
fn bad_config_is_refused_naming_the_field() {
    let cases = [
        (
            IntegratorConfig {
                min_depth_m: 0.0,
                ..IntegratorConfig::default()
            },
            "min_depth_m",
        ),
        (
            IntegratorConfig {
                max_depth_m: 0.05,
                ..IntegratorConfig::default()
            },
            "max_depth_m",
        ),
        (
            IntegratorConfig {
                max_weight: f32::NAN,
                ..IntegratorConfig::default()
            },
            "max_weight",
        ),
        (
            IntegratorConfig {
                weighting: ObservationWeight::FallingWithDepth {
                    reference_depth_m: -1.0,
                },
                ..IntegratorConfig::default()
            },
            "reference_depth_m",
        ),
    ];
    for (config, field) in cases {
        let err = TsdfIntegrator::new(config).unwrap_err();
        assert!(err.to_string().contains(field), "{field}: {err}");
    }
}

#[test]
fn sorting_deduplication_gives_the_same_map() {
    let grid = integrate_all(one_thread());
    let mut m = map();
    let mut integ = integrator(one_thread());
    integ.set_dedup_grid_cells(64);
    for (k, pose, depth) in room_frames() {
        integ.integrate(&mut m, &frame(k, pose, &depth)).unwrap();
    }
    assert_eq!(grid.sorted_keys(), m.sorted_keys());
    assert_same_voxels(&observed_voxels(&grid), &observed_voxels(&m));
}

#[test]
fn frames_touching_too_many_blocks_are_refused() {
    // 1 cm voxels, a 16×12 camera and a wall at 50 m: one pixel covers 5 m
    let k = intrinsics(16, 12);
    let pose = look_at([0.0, 0.0, 1.0], [1.0, 0.0, 1.0]);
    let wall = Plane {
        n: Vector3::x(),
        c: 50.0,
    };
    let depth = render(&k, &pose, &[wall]);
    let mut m = VoxelMap::new(MapParams::new(0.01, 0.03).unwrap());
    let mut integ = integrator(IntegratorConfig {
        max_depth_m: 60.0,
        ..one_thread()
    });
    let err = integ
        .integrate(&mut m, &frame(k, pose, &depth))
        .unwrap_err();
    assert!(matches!(err, IntegrateError::TooManyBlocks { .. }), "{err}");
    assert!(m.is_empty());
    assert_eq!(m.version(), 0);
}

#[test]
fn no_block_without_an_observation_is_allocated() {
    let m = integrate_all(one_thread());
    for (key, block) in m.blocks() {
        assert!(
            block.weight.iter().any(|&w| w > 0.0),
            "{key:?} never observed"
        );
    }
}

#[test]
fn empty_and_invalid_depth_integrates_nothing() {
    let k = intrinsics(16, 12);
    let pose = look_at([0.0, 0.0, 1.0], [1.0, 0.0, 1.0]);
    let mut m = map();
    let mut integ = integrator(one_thread());
    for value in [0.0, f32::NAN, -1.0, 0.05, 9.0, f32::INFINITY] {
        let depth = vec![value; k.pixel_count()];
        let stats = integ.integrate(&mut m, &frame(k, pose, &depth)).unwrap();
        assert_eq!(stats.valid_pixels, 0);
        assert_eq!(stats.voxels_updated, 0);
    }
    assert!(m.is_empty());
    assert_eq!(m.version(), 6);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn tsdf_and_weights_stay_bounded(
        seed in any::<u64>(),
        frames in 1usize..4,
        max_weight in 1.0f32..4.0,
        falling in any::<bool>(),
        ray in any::<bool>(),
        eye in prop::array::uniform3(-2.0f64..2.0),
        yaw in -3.2f64..3.2,
        pitch in -1.2f64..1.2,
    ) {
        let k = intrinsics(24, 18);
        let mut m = map();
        let mut integ = integrator(IntegratorConfig {
            max_weight,
            weighting: if falling {
                ObservationWeight::FallingWithDepth { reference_depth_m: 1.0 }
            } else {
                ObservationWeight::Constant
            },
            distance: if ray { SignedDistance::AlongRay } else { SignedDistance::ZDepth },
            ..one_thread()
        });
        let mut state = seed | 1;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let target = [eye[0] + yaw.cos() * pitch.cos(), eye[1] + yaw.sin() * pitch.cos(), eye[2] + pitch.sin()];
        let pose = look_at(eye, target);
        for _ in 0..frames {
            // random depths, some invalid, some out of range
            let depth: Vec<f32> = (0..k.pixel_count())
                .map(|_| {
                    let r = next();
                    if r < 0.1 { 0.0 } else if r < 0.15 { f32::NAN } else { (r * 6.0) as f32 }
                })
                .collect();
            let color: Vec<u8> = (0..3 * k.pixel_count()).map(|_| (next() * 255.0) as u8).collect();
            let f = DepthFrame { color: Some(&color), ..frame(k, pose, &depth) };
            integ.integrate(&mut m, &f).unwrap();
        }
        for (_, block) in m.blocks() {
            for n in 0..BLOCK_VOXELS {
                let (t, w) = (block.tsdf[n], block.weight[n]);
                prop_assert!(t.is_finite() && (-TRUNC..=TRUNC).contains(&t), "tsdf {}", t);
                prop_assert!(w.is_finite() && (0.0..=max_weight).contains(&w), "weight {}", w);
            }
        }
    }
}
