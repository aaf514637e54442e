//! The MJCF (`MuJoCo` XML) of a scene.
//!
//! Geom names follow the scene description: `floor` (the ground plane), `floor:<room>` (a room's
//! floor finish, visual only), `wall:<room>:<side>:<k>`, and for objects one body
//! `obj:<label>:<n>` holding geoms `obj:<label>:<n>:<part>`. Each room has a ceiling light
//! `light:<room>`. Numbers are written with at most four decimals and no `-0`, elements in the
//! scene's order, so the same scene always gives the same bytes. The visual settings are the
//! fast headless ones from DESIGN §7 (no shadows, no multisampling).

use std::fmt::Write as _;

use super::{Geom, Scene, Shape};

/// The physics timestep written into the MJCF.
pub const TIMESTEP_S: f64 = 0.002;

/// A number with at most four decimals, trailing zeros and `-0` removed.
fn num(v: f64) -> String {
    let mut s = format!("{v:.4}");
    if s.contains('.') {
        while s.ends_with('0') {
            s.pop();
        }
        if s.ends_with('.') {
            s.pop();
        }
    }
    if s == "-0" {
        "0".clone_into(&mut s);
    }
    s
}

fn nums(values: &[f64]) -> String {
    values.iter().map(|v| num(*v)).collect::<Vec<_>>().join(" ")
}

/// Writes one geom element; `origin` is subtracted from its centre (its body's position).
fn geom(out: &mut String, indent: &str, g: &Geom, origin: [f64; 3]) {
    let pos = [
        g.centre[0] - origin[0],
        g.centre[1] - origin[1],
        g.centre[2] - origin[2],
    ];
    let (kind, size) = match g.shape {
        Shape::Box { half_size } => ("box", nums(&half_size)),
        Shape::Cylinder {
            radius_m,
            half_height_m,
        } => ("cylinder", nums(&[radius_m, half_height_m])),
    };
    let class = if g.collides { "" } else { " class=\"visual\"" };
    let _ = writeln!(
        out,
        "{indent}<geom name=\"{}\"{class} type=\"{kind}\" pos=\"{}\" size=\"{size}\" rgba=\"{}\"/>",
        g.name,
        nums(&pos),
        nums(&g.colour.rgba),
    );
}

/// The MJCF of a scene.
pub fn write_mjcf(scene: &Scene) -> String {
    let mut out = String::with_capacity(64 * 1024);
    let b = scene.bounds;
    let centre = b.centre();
    let _ = writeln!(out, "<mujoco model=\"{}\">", scene.scene_id);
    let _ = writeln!(
        out,
        "  <!-- gta-sim house generator v{} from seed {}: {} rooms, {} doorways, {} objects -->",
        scene.generator_version,
        scene.seed,
        scene.rooms.len(),
        scene.doorways.len(),
        scene.objects.len()
    );
    out.push_str("  <compiler angle=\"radian\" autolimits=\"true\"/>\n");
    let _ = writeln!(
        out,
        "  <option timestep=\"{}\" gravity=\"0 0 -9.81\" integrator=\"implicitfast\"/>",
        num(TIMESTEP_S)
    );
    out.push_str(concat!(
        "  <visual>\n",
        "    <global offwidth=\"640\" offheight=\"480\"/>\n",
        "    <quality shadowsize=\"0\" offsamples=\"0\"/>\n",
        "    <headlight ambient=\"0.35 0.35 0.35\" diffuse=\"0.4 0.4 0.4\" specular=\"0 0 0\"/>\n",
        "    <map znear=\"0.01\" zfar=\"60\"/>\n",
        "  </visual>\n",
        "  <default>\n",
        "    <geom friction=\"0.8 0.005 0.0001\"/>\n",
        "    <default class=\"visual\">\n",
        "      <geom contype=\"0\" conaffinity=\"0\"/>\n",
        "    </default>\n",
        "  </default>\n",
        "  <worldbody>\n",
    ));
    let _ = writeln!(
        out,
        "    <geom name=\"floor\" type=\"plane\" pos=\"{} 0\" size=\"{} 0.1\" rgba=\"{}\"/>",
        nums(&centre),
        nums(&[b.size_x() / 2.0 + 1.0, b.size_y() / 2.0 + 1.0]),
        nums(&super::colour::of(super::colour::GROUND).rgba),
    );
    for room in &scene.rooms {
        let c = room.rect.centre();
        // The floor of the room's storey (0 on the ground floor, see `storey`).
        let floor_z = f64::from(room.level) * (scene.wall_height_m + super::storey::SLAB_M);
        let _ = writeln!(
            out,
            "    <light name=\"light:{}\" pos=\"{} {}\" dir=\"0 0 -1\" directional=\"false\" castshadow=\"false\" diffuse=\"0.3 0.3 0.3\" specular=\"0 0 0\"/>",
            room.id,
            nums(&c),
            num(floor_z + scene.wall_height_m - 0.05),
        );
        let i = room.interior;
        let finish = Geom {
            name: format!("floor:{}", room.id),
            shape: Shape::Box {
                half_size: [i.size_x() / 2.0, i.size_y() / 2.0, 0.001],
            },
            centre: [i.centre()[0], i.centre()[1], floor_z + 0.001],
            colour: room.floor_colour.clone(),
            collides: false,
        };
        geom(&mut out, "    ", &finish, [0.0; 3]);
    }
    for wall in &scene.walls {
        geom(&mut out, "    ", &wall.geom, [0.0; 3]);
    }
    for object in &scene.objects {
        let _ = writeln!(
            out,
            "    <body name=\"{}\" pos=\"{}\">",
            object.id,
            nums(&object.position)
        );
        for part in &object.parts {
            geom(&mut out, "      ", part, object.position);
        }
        out.push_str("    </body>\n");
    }
    out.push_str("  </worldbody>\n</mujoco>\n");
    out
}

/// The number of geoms [`write_mjcf`] writes for a scene.
pub fn geom_count(scene: &Scene) -> usize {
    1 + scene.rooms.len()
        + scene.walls.len()
        + scene.objects.iter().map(|o| o.parts.len()).sum::<usize>()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::generate_house;

    #[test]
    fn numbers_are_short_and_never_negative_zero() {
        assert_eq!(num(1.0), "1");
        assert_eq!(num(0.125), "0.125");
        assert_eq!(num(-0.00001), "0");
        assert_eq!(num(2.345_678), "2.3457");
        assert_eq!(num(-1.5), "-1.5");
    }

    #[test]
    fn the_same_seed_gives_the_same_bytes() {
        let a = write_mjcf(&generate_house(3));
        let b = write_mjcf(&generate_house(3));
        assert_eq!(a, b);
        assert_ne!(a, write_mjcf(&generate_house(4)));
        assert!(a.contains("<geom name=\"floor\" type=\"plane\""));
        assert!(a.contains("name=\"wall:hallway_0:"));
        assert!(a.contains("<body name=\"obj:"));
        assert_eq!(
            a.matches("<geom name=").count(),
            geom_count(&generate_house(3))
        );
    }
}
