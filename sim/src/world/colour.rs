//! Named colours: every colour in a scene has a name an instruction can use ("the red sofa",
//! "the room with pale blue walls").

use serde::{Deserialize, Serialize};

/// A colour with the name an instruction would use for it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Colour {
    /// The colour's name in plain English ("red", "pale blue", "light wood").
    pub name: String,
    /// Red, green, blue and alpha in `[0, 1]`.
    pub rgba: [f64; 4],
}

impl Colour {
    /// An opaque colour from a name and 8-bit red, green and blue.
    pub fn new(name: &str, rgb: [u8; 3]) -> Self {
        Self {
            name: name.to_owned(),
            rgba: [
                f64::from(rgb[0]) / 255.0,
                f64::from(rgb[1]) / 255.0,
                f64::from(rgb[2]) / 255.0,
                1.0,
            ],
        }
    }
}

/// A palette entry: a name and 8-bit RGB.
pub type Swatch = (&'static str, [u8; 3]);

/// Wall paints; each room of a house gets a different one.
pub const WALLS: &[Swatch] = &[
    ("white", [240, 240, 236]),
    ("cream", [243, 229, 196]),
    ("light grey", [200, 200, 200]),
    ("pale blue", [176, 206, 230]),
    ("sage green", [178, 196, 160]),
    ("pale yellow", [246, 232, 150]),
    ("peach", [246, 196, 160]),
    ("lavender", [196, 180, 226]),
    ("mint green", [170, 230, 200]),
    ("terracotta", [200, 110, 80]),
    ("dark blue", [50, 70, 130]),
    ("pink", [236, 170, 190]),
];

/// Floor finishes.
pub const FLOORS: &[Swatch] = &[
    ("light wood", [205, 170, 125]),
    ("dark wood", [110, 70, 45]),
    ("grey tile", [150, 150, 155]),
    ("white tile", [225, 225, 225]),
    ("beige carpet", [210, 195, 165]),
    ("blue carpet", [90, 110, 160]),
];

/// Fabrics and painted surfaces (sofas, beds, chairs, lamp shades, rugs).
pub const FABRICS: &[Swatch] = &[
    ("red", [190, 40, 40]),
    ("blue", [40, 80, 180]),
    ("green", [50, 140, 60]),
    ("yellow", [230, 200, 40]),
    ("orange", [230, 120, 30]),
    ("purple", [120, 60, 150]),
    ("grey", [128, 128, 128]),
    ("black", [30, 30, 30]),
    ("white", [240, 240, 240]),
    ("brown", [120, 75, 40]),
    ("beige", [215, 200, 165]),
    ("navy", [30, 40, 90]),
    ("teal", [30, 130, 130]),
    ("pink", [230, 130, 170]),
];

/// Wooden and painted furniture (tables, desks, shelves, wardrobes).
pub const WOODS: &[Swatch] = &[
    ("brown", [120, 75, 40]),
    ("dark brown", [75, 45, 25]),
    ("light brown", [185, 140, 90]),
    ("white", [235, 235, 230]),
    ("black", [35, 35, 35]),
    ("grey", [130, 130, 130]),
];

/// Appliances and sanitary ware.
pub const APPLIANCES: &[Swatch] = &[
    ("white", [240, 240, 240]),
    ("silver", [190, 192, 198]),
    ("black", [30, 30, 30]),
];

/// Plant pots.
pub const POTS: &[Swatch] = &[
    ("terracotta", [190, 100, 60]),
    ("white", [240, 240, 240]),
    ("grey", [128, 128, 128]),
    ("black", [30, 30, 30]),
];

/// Foliage.
pub const FOLIAGE: &[Swatch] = &[("green", [50, 140, 60]), ("dark green", [25, 90, 35])];

/// Sanitary ware is white.
pub const PORCELAIN: Swatch = ("white", [245, 245, 245]);

/// Metal parts (lamp poles, chair columns).
pub const METAL: Swatch = ("silver", [190, 192, 198]);

/// Screens.
pub const SCREEN: Swatch = ("black", [20, 20, 22]);

/// The floor outside the rooms.
pub const GROUND: Swatch = ("grey", [110, 110, 110]);

/// The colour of a swatch.
pub fn of(swatch: Swatch) -> Colour {
    Colour::new(swatch.0, swatch.1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wall_colour_names_are_distinct() {
        let mut names: Vec<_> = WALLS.iter().map(|s| s.0).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), WALLS.len());
        assert!(
            WALLS.len() >= 7,
            "a house has up to 7 rooms, each needs its own wall colour"
        );
    }

    #[test]
    fn rgb_is_scaled_to_unit_range() {
        let c = Colour::new("x", [255, 0, 51]);
        assert_eq!(c.rgba, [1.0, 0.0, 0.2, 1.0]);
    }
}
