//! The RGB-D camera against `MuJoCo` itself: rendered depth against ray casting on a generated
//! house, colours against the MJCF, back-projection with the reported intrinsics against known
//! geometry, and the depth model on real frames.
//!
//! These need headless EGL (`libegl1 libegl-mesa0 libgl1-mesa-dri` on Debian; `.ci/run` installs
//! them) and fail, saying so, without it.

// Pixel loops index several images of the same size at once.
#![allow(clippy::needless_range_loop)]

use gta_sim::camera::{
    CameraConfig, DEFAULT_GEOM_GROUPS, DepthNoise, Intrinsics, RgbdCamera, RgbdFrame, depth_edges,
    model_camera_pose, ray_cast_depth, world_from_optical,
};
use gta_sim::physics::Physics;
use gta_sim::world::{generate_house, mjcf::write_mjcf};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// A 6 × 5 × 2.5 m box room (inner faces at x = ±3, y = ±2.5, z = 0 and 2.5) with a red box
/// (0.6 × 0.6 × 1 m, centre (1.5, 0, 0.5)), a thin "shell" in geom group 3 (hidden by default)
/// and a model camera; only the headlight, so a surface's
/// colour is its rgba times a grey factor.
const ROOM: &str = r#"<mujoco>
  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6" specular="0 0 0"/>
  </visual>
  <worldbody>
    <geom name="floor" type="plane" size="3 2.5 0.1" rgba="0.5 0.5 0.5 1"/>
    <geom name="wall_east" type="box" pos="3.05 0 1.25" size="0.05 2.6 1.25" rgba="0.2 0.7 0.3 1"/>
    <geom name="wall_west" type="box" pos="-3.05 0 1.25" size="0.05 2.6 1.25" rgba="0.2 0.3 0.8 1"/>
    <geom name="wall_north" type="box" pos="0 2.55 1.25" size="3.1 0.05 1.25" rgba="0.8 0.8 0.2 1"/>
    <geom name="wall_south" type="box" pos="0 -2.55 1.25" size="3.1 0.05 1.25" rgba="0.7 0.4 0.1 1"/>
    <geom name="ceiling" type="box" pos="0 0 2.55" size="3.1 2.6 0.05" rgba="0.9 0.9 0.9 1"/>
    <geom name="red_box" type="box" pos="1.5 0 0.5" size="0.3 0.3 0.5" rgba="0.85 0.1 0.1 1"/>
    <geom name="shell" group="3" type="box" pos="-2 0 0.8" size="0.05 0.2 0.2" rgba="1 1 1 1"/>
    <camera name="corner" pos="-2.5 -2 1.5" xyaxes="0.6 -0.8 0 0.3 0.225 0.927" fovy="50"/>
  </worldbody>
</mujoco>"#;

fn physics(mjcf: &str) -> Physics {
    let mut physics = Physics::from_mjcf(mjcf).expect("the MJCF loads");
    physics.data_mut().forward();
    physics
}

/// The camera, or a failure that says which packages headless rendering needs.
fn camera(physics: &Physics, config: CameraConfig) -> RgbdCamera {
    RgbdCamera::new(physics.model(), config).unwrap_or_else(|err| panic!("{err}"))
}

/// The optical frame of a camera at `position` whose body (x forward, z up) has these angles.
fn optical_pose(position: [f64; 3], yaw_rad: f64, pitch_rad: f64, roll_rad: f64) -> Isometry3<f64> {
    world_from_optical(&Isometry3::from_parts(
        Translation3::new(position[0], position[1], position[2]),
        UnitQuaternion::from_euler_angles(roll_rad, pitch_rad, yaw_rad),
    ))
}

fn config(intrinsics: Intrinsics) -> CameraConfig {
    CameraConfig {
        intrinsics,
        ..CameraConfig::default()
    }
}

/// Pixels next to a depth discontinuity of `depth`, grown by one pixel.
fn edge_mask(depth: &[f32], w: usize, h: usize) -> Vec<bool> {
    let edges = depth_edges(depth, w, h, 0.03, 0.03);
    let mut grown = edges.clone();
    for v in 0..h {
        for u in 0..w {
            if edges[v * w + u] {
                for (du, dv) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                    let (x, y) = (u as i64 + du, v as i64 + dv);
                    if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                        grown[y as usize * w + x as usize] = true;
                    }
                }
            }
        }
    }
    grown
}

/// Compares a rendered frame's depth with ray casting from the same pose: (median absolute
/// error, fraction within 3 cm, pixels compared), edges excluded.
fn compare_with_rays(physics: &mut Physics, frame: &RgbdFrame) -> (f64, f64, usize) {
    let k = frame.intrinsics;
    let (w, h) = (k.width as usize, k.height as usize);
    let truth = ray_cast_depth(
        physics,
        &k,
        &frame.world_from_camera,
        DEFAULT_GEOM_GROUPS,
        20.0,
    );
    let edges = edge_mask(&truth.depth_m, w, h);
    let mut errors = Vec::new();
    for i in 0..w * h {
        if edges[i] {
            continue;
        }
        let (d, t) = (f64::from(frame.depth_m[i]), f64::from(truth.depth_m[i]));
        errors.push(if d > 0.0 && t > 0.0 {
            (d - t).abs()
        } else if d == 0.0 && t == 0.0 {
            0.0
        } else {
            f64::INFINITY
        });
    }
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    let within = errors.iter().filter(|e| **e <= 0.03).count() as f64 / errors.len() as f64;
    // what was compared is mostly surfaces, not empty space (houses have no ceiling)
    let with_depth = (0..w * h)
        .filter(|&i| !edges[i] && truth.depth_m[i] > 0.3)
        .count();
    assert!(
        with_depth * 2 >= errors.len(),
        "{with_depth} of {} pixels see a surface",
        errors.len()
    );
    (median, within, errors.len())
}

#[test]
fn rendered_depth_agrees_with_ray_casting_in_a_generated_house() {
    let scene = generate_house(3);
    let mut physics = physics(&write_mjcf(&scene));
    let mut cam = camera(&physics, config(Intrinsics::d435_at(320, 240)));
    let mut checked = 0;
    for (r, room) in scene.rooms.iter().enumerate().take(3) {
        let [x, y] = room.interior.centre();
        let yaw = 0.7 + 2.1 * r as f64;
        for (pitch, roll) in [(0.0, 0.0), (0.35, 0.2)] {
            let pose = optical_pose([x, y, 1.2], yaw, pitch, roll);
            let frame = cam.render(&mut physics, &pose, 0).unwrap();
            let (median, within, n) = compare_with_rays(&mut physics, &frame);
            eprintln!(
                "room {}: median {median:.7} m, {within:.5} within 3 cm, {n} px",
                room.id
            );
            assert!(
                n > 320 * 240 / 2,
                "room {}: only {n} pixels off edges",
                room.id
            );
            assert!(median < 0.01, "room {}: median error {median} m", room.id);
            assert!(within >= 0.99, "room {}: {within} within 3 cm", room.id);
            checked += 1;
        }
    }
    assert_eq!(checked, 6);
}

#[test]
fn depth_is_z_depth_and_exact_on_a_wall_facing_the_camera() {
    let mut physics = physics(ROOM);
    let far = CameraConfig {
        near_m: 0.01,
        far_m: 100.0,
        ..config(Intrinsics::d435())
    };
    let mut cam = camera(&physics, far);
    // at (-2.5, 1, 1.6) looking along -x at the west wall (x = -3): every pixel sees the wall
    // 0.5 m away in z-depth, whatever its ray's angle
    let pose = optical_pose([-2.5, 1.0, 1.6], std::f64::consts::PI, 0.0, 0.0);
    let frame = cam.render(&mut physics, &pose, 0).unwrap();
    let k = frame.intrinsics;
    for (u, v) in [
        (0, 0),
        (639, 0),
        (0, 479),
        (639, 479),
        (320, 240),
        (100, 400),
    ] {
        let d = frame.depth_at(u, v);
        assert!((f64::from(d) - 0.5).abs() < 1e-4, "({u}, {v}): {d}");
    }
    // and with the near plane at 0.01 m and far at 100 m, a far wall is as exact
    let pose = optical_pose([2.9, 1.0, 1.6], std::f64::consts::PI, 0.0, 0.0);
    let frame = cam.render(&mut physics, &pose, 0).unwrap();
    let (u, v) = (k.cx.round() as u32, k.cy.round() as u32);
    let d = f64::from(frame.depth_at(u, v));
    assert!((d - 5.9).abs() < 1e-3, "far wall: {d}");
}

/// The colour's chromaticity: each channel over the sum (a grey lighting factor cancels).
fn chroma(rgb: [f64; 3]) -> [f64; 3] {
    let s = rgb.iter().sum::<f64>().max(1e-9);
    rgb.map(|c| c / s)
}

#[test]
fn colours_are_the_mjcf_colours_under_grey_light() {
    let mut physics = physics(ROOM);
    let mut cam = camera(&physics, config(Intrinsics::d435_at(320, 240)));
    let model_rgba: Vec<[f32; 4]> = physics.model().geom_rgba().to_vec();
    let mut seen = std::collections::BTreeSet::new();
    // looking at the red box, then around the room
    for yaw in [0.0, 1.5, 3.0, 4.5] {
        let pose = optical_pose([-1.0, 0.0, 0.8], yaw, 0.15, 0.0);
        let frame = cam.render(&mut physics, &pose, 0).unwrap();
        let k = frame.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let truth = cam.ray_cast(&mut physics, &pose);
        let edges = edge_mask(&truth.depth_m, w, h);
        let mut per_geom = std::collections::BTreeMap::<usize, Vec<f64>>::new();
        for i in 0..w * h {
            let Some(g) = truth.geom[i] else { continue };
            if edges[i] {
                continue;
            }
            let px = [0, 1, 2].map(|c| f64::from(frame.rgb[3 * i + c]));
            let want = chroma([0, 1, 2].map(|c| f64::from(model_rgba[g][c])));
            let got = chroma(px);
            let err = (0..3).map(|c| (got[c] - want[c]).abs()).fold(0.0, f64::max);
            per_geom.entry(g).or_default().push(err);
        }
        for (g, mut errs) in per_geom {
            if errs.len() < 50 {
                continue;
            }
            errs.sort_by(f64::total_cmp);
            let median = errs[errs.len() / 2];
            let name = physics.geom_name(g).unwrap_or("?").to_owned();
            assert!(median < 0.03, "{name}: median chromaticity error {median}");
            seen.insert(name);
        }
        if yaw == 0.0 {
            // the red box fills the centre: red-dominant there
            let [r, g, b] = frame.rgb_at(160, 120);
            assert!(r > 120 && r > 3 * g.max(b), "centre pixel {r} {g} {b}");
        }
    }
    for name in [
        "red_box",
        "wall_east",
        "wall_west",
        "wall_north",
        "wall_south",
        "floor",
    ] {
        assert!(seen.contains(name), "{name} not checked; saw {seen:?}");
    }
}

/// Distance from `p` to the nearest surface of `ROOM`.
fn room_surface_distance(p: &Point3<f64>) -> f64 {
    let planes = [
        (p.x - 3.0).abs(),
        (p.x + 3.0).abs(),
        (p.y - 2.5).abs(),
        (p.y + 2.5).abs(),
        p.z.abs(),
        (p.z - 2.5).abs(),
    ];
    // the red box's signed distance, taken absolute
    let q = Vector3::new(
        (p.x - 1.5).abs() - 0.3,
        p.y.abs() - 0.3,
        (p.z - 0.5).abs() - 0.5,
    );
    let outside = q.map(|c| c.max(0.0)).norm();
    let inside = q.x.max(q.y).max(q.z).min(0.0);
    let box_distance = (outside + inside).abs();
    planes.into_iter().fold(box_distance, f64::min)
}

#[test]
fn pixels_back_project_onto_the_geometry_with_the_reported_intrinsics() {
    let mut physics = physics(ROOM);
    // not centred, not square: the frustum follows any pinhole
    let intrinsics = Intrinsics {
        width: 320,
        height: 240,
        fx: 200.0,
        fy: 215.0,
        cx: 171.3,
        cy: 108.6,
    };
    for intrinsics in [intrinsics, Intrinsics::d435()] {
        let mut cam = camera(&physics, config(intrinsics));
        let pose = optical_pose([-1.2, 0.9, 1.1], -0.4, 0.25, -0.15);
        let frame = cam.render(&mut physics, &pose, 0).unwrap();
        let k = cam.camera_info();
        assert_eq!(
            [k.k[0], k.k[2], k.k[4], k.k[5]],
            [intrinsics.fx, intrinsics.cx, intrinsics.fy, intrinsics.cy]
        );
        let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
        let edges = edge_mask(&frame.depth_m, w, h);
        let mut worst: f64 = 0.0;
        let mut n = 0;
        for v in (0..h).step_by(3) {
            for u in (0..w).step_by(3) {
                let i = v * w + u;
                let d = f64::from(frame.depth_m[i]);
                if edges[i] || d == 0.0 {
                    continue;
                }
                let p_cam = intrinsics.back_project(u as f64, v as f64, d);
                let p_world = frame.world_from_camera * p_cam;
                worst = worst.max(room_surface_distance(&p_world));
                n += 1;
            }
        }
        assert!(n > w * h / 12, "{n} pixels");
        assert!(
            worst < 0.01,
            "{intrinsics:?}: a pixel lands {worst} m off the geometry"
        );
    }
}

#[test]
fn a_model_camera_renders_its_own_view() {
    let mut physics = physics(ROOM);
    let mut cam =
        RgbdCamera::from_model_camera(physics.model(), "corner", 160, 120, CameraConfig::default())
            .unwrap_or_else(|err| panic!("{err}"));
    assert!((cam.intrinsics().vertical_fov_rad().to_degrees() - 50.0).abs() < 1e-9);
    let pose = model_camera_pose(physics.data(), "corner").unwrap();
    // the camera's optical axis is the MJCF camera's -z: x axis (0.6, -0.8, 0) × y (0.3, 0.225,
    // 0.927) gives z, the optical z is its opposite
    let x = Vector3::new(0.6, -0.8, 0.0);
    let y = Vector3::new(0.3, 0.225, 0.927).normalize();
    let forward = -x.cross(&y).normalize();
    assert!((pose.rotation * Vector3::z() - forward).norm() < 1e-3);
    assert!((pose.rotation * Vector3::x() - x).norm() < 1e-3);
    let frame = cam.render(&mut physics, &pose, 42).unwrap();
    assert_eq!(frame.stamp_ns, 42);
    let (median, within, _) = compare_with_rays(&mut physics, &frame);
    assert!(median < 0.01 && within >= 0.99, "{median} {within}");
    assert!(cam.render(&mut physics, &pose, 0).is_ok());
    assert!(
        RgbdCamera::from_model_camera(physics.model(), "nope", 8, 8, CameraConfig::default())
            .is_err()
    );
}

#[test]
fn the_depth_model_on_rendered_frames_is_seeded_and_switchable() {
    let mut physics = physics(ROOM);
    let k = Intrinsics::d435_at(160, 120);
    let pose = optical_pose([-1.0, 0.3, 0.9], 0.2, 0.1, 0.0);
    let noisy = |seed| CameraConfig {
        noise: Some(DepthNoise::d435(seed)),
        ..config(k)
    };
    let render = |config: CameraConfig, physics: &mut Physics| {
        let mut cam = camera(physics, config);
        let a = cam.render(physics, &pose, 0).unwrap();
        let b = cam.render(physics, &pose, 1).unwrap();
        (a, b)
    };
    let (ideal, ideal_again) = render(config(k), &mut physics);
    assert_eq!(
        ideal.depth_m, ideal_again.depth_m,
        "ideal depth has no noise"
    );
    let (a0, a1) = render(noisy(5), &mut physics);
    let (b0, b1) = render(noisy(5), &mut physics);
    assert_eq!((a0.sequence, a1.sequence), (0, 1));
    assert_eq!(
        a0.depth_m, b0.depth_m,
        "same seed, same frame number: same image"
    );
    assert_eq!(a1.depth_m, b1.depth_m);
    assert_ne!(a0.depth_m, a1.depth_m, "each frame draws new noise");
    let (c0, _) = render(noisy(6), &mut physics);
    assert_ne!(a0.depth_m, c0.depth_m);
    assert_eq!(a0.rgb, ideal.rgb, "colour is untouched");
    // the error against the ideal image: small mean, about σ(z) = a·z² in size
    let model = DepthNoise::d435(5);
    let (mut sum, mut sum_sq_norm, mut n, mut dropped_edges) = (0.0, 0.0, 0usize, 0usize);
    let edges = depth_edges(
        &ideal.depth_m,
        160,
        120,
        model.edge_jump_m,
        model.edge_jump_ratio,
    );
    for i in 0..ideal.depth_m.len() {
        let (z, d) = (f64::from(ideal.depth_m[i]), f64::from(a0.depth_m[i]));
        if edges[i] {
            dropped_edges += usize::from(d == 0.0);
            continue;
        }
        if (model.min_range_m..=model.max_range_m).contains(&z) {
            assert!(d > 0.0);
            sum += d - z;
            sum_sq_norm += ((d - z) / model.sigma_m(z)).powi(2);
            n += 1;
        } else {
            assert_eq!(d, 0.0, "out of range: {z}");
        }
    }
    let edge_count = edges.iter().filter(|e| **e).count();
    assert!(edge_count > 0 && dropped_edges == edge_count);
    let normalised_std = (sum_sq_norm / n as f64).sqrt();
    assert!(
        (sum / n as f64).abs() < 0.002,
        "mean error {}",
        sum / n as f64
    );
    assert!(
        (normalised_std - 1.0).abs() < 0.05,
        "error / σ(z) has std {normalised_std}"
    );
    let mm = a0.depth_mm();
    assert!(
        mm.iter()
            .zip(&a0.depth_m)
            .all(|(&m, &d)| (f64::from(m) - f64::from(d) * 1000.0).abs() <= 0.5 + 1e-3)
    );
}

#[test]
fn cameras_see_only_their_geom_groups() {
    let mut physics = physics(ROOM);
    let pose = optical_pose([-2.5, 0.0, 0.8], 0.0, 0.0, 0.0);
    let k = Intrinsics::d435_at(160, 120);
    let mut default = camera(&physics, config(k));
    let mut all = camera(
        &physics,
        CameraConfig {
            geom_groups: [true; 6],
            ..config(k)
        },
    );
    let (u, v) = (80, 60);
    // the red box's face at x = 1.2 is 3.7 m ahead; the shell's at x = -2.05 is 0.45 m
    let seen = |frame: &RgbdFrame| f64::from(frame.depth_at(u, v));
    let d = seen(&default.render(&mut physics, &pose, 0).unwrap());
    assert!((d - 3.7).abs() < 1e-3, "{d}");
    let d = seen(&all.render(&mut physics, &pose, 0).unwrap());
    assert!((d - 0.45).abs() < 1e-3, "{d}");
    let i = v as usize * 160 + u as usize;
    assert!((f64::from(default.ray_cast(&mut physics, &pose).depth_m[i]) - 3.7).abs() < 1e-3);
    assert!((f64::from(all.ray_cast(&mut physics, &pose).depth_m[i]) - 0.45).abs() < 1e-3);
}

#[test]
fn a_missing_egl_is_reported_with_the_packages_to_install() {
    let err = gta_sim::camera::CameraError::EglUnavailable {
        detail: "no EGL library".into(),
    };
    let message = err.to_string();
    assert!(
        message.contains("apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri"),
        "{message}"
    );
}

#[test]
fn the_drones_forward_camera_sees_the_house_and_not_the_drone() {
    use gta_sim::vehicle::drone;
    let scene = generate_house(3);
    let [x, y] = scene.rooms[0].interior.centre();
    // at flight height, where the tilted camera sees the room (on the ground it sees mostly
    // the floor within 0.3 m)
    let start = drone::StartPose {
        position: [x, y, 1.2],
        yaw_rad: 0.5,
    };
    let mjcf = drone::insert_into_mjcf(&write_mjcf(&scene), &start).unwrap();
    let mut physics = physics(&mjcf);
    let mut cam = RgbdCamera::from_model_camera(
        physics.model(),
        drone::CAMERA,
        320,
        240,
        CameraConfig::default(),
    )
    .unwrap_or_else(|err| panic!("{err}"));
    let pose = model_camera_pose(physics.data(), drone::CAMERA).unwrap();
    // looking along the body's +x (heading 0.5 rad) tilted down by the camera's pitch, image x
    // to the body's right (the MJCF writes the start quaternion to five decimals)
    let forward = pose.rotation * Vector3::z();
    let (sp, cp) = drone::CAMERA_PITCH_DOWN_RAD.sin_cos();
    assert!(
        (forward - Vector3::new(cp * 0.5f64.cos(), cp * 0.5f64.sin(), -sp)).norm() < 1e-4,
        "{forward:?}"
    );
    assert!(
        (pose.rotation * Vector3::x() - Vector3::new(0.5f64.sin(), -0.5f64.cos(), 0.0)).norm()
            < 1e-4
    );
    let frame = cam.render(&mut physics, &pose, 0).unwrap();
    let truth = cam.ray_cast(&mut physics, &pose);
    let own = truth
        .geom
        .iter()
        .flatten()
        .filter(|&&g| physics.geom_name(g).is_some_and(|n| n.starts_with("drone")))
        .count();
    assert_eq!(
        own, 0,
        "the drone's own geoms fill {own} pixels of its camera"
    );
    let (median, within, _) = compare_with_rays(&mut physics, &frame);
    assert!(median < 0.01 && within >= 0.99, "{median} {within}");
}
