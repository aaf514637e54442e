//! The geofence: the area the robot may be in (an axis-aligned box or a simple polygon in the
//! world x-y plane) and a ceiling (world z, metres above the start floor).

use thiserror::Error;

/// Why a geofence could not be built.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GeofenceError {
    /// A coordinate or the ceiling is NaN or infinite.
    #[error("geofence {field} is not finite")]
    NotFinite {
        /// The offending field.
        field: &'static str,
    },
    /// A box whose minimum is not below its maximum on some axis.
    #[error("geofence box is empty: min {min:?} must be below max {max:?} on both axes")]
    EmptyBox {
        /// The box's minimum corner.
        min: [f64; 2],
        /// The box's maximum corner.
        max: [f64; 2],
    },
    /// A polygon with fewer than three corners or no area.
    #[error("geofence polygon needs at least three corners enclosing an area, got {corners}")]
    DegeneratePolygon {
        /// How many corners were given.
        corners: usize,
    },
}

/// The horizontal part of a geofence.
#[derive(Debug, Clone, PartialEq)]
pub enum Area {
    /// `min ≤ (x, y) ≤ max`, boundary included.
    Box {
        /// Lower corner, metres.
        min: [f64; 2],
        /// Upper corner, metres.
        max: [f64; 2],
    },
    /// A simple polygon (corners in order, either orientation; the closing edge is implied),
    /// even-odd rule.
    Polygon(Vec<[f64; 2]>),
}

/// Where the robot may be.
#[derive(Debug, Clone, PartialEq)]
pub struct Geofence {
    area: Area,
    max_altitude_m: f64,
}

/// How a point breaks the geofence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Violation {
    /// Outside the horizontal area.
    Outside,
    /// Above the ceiling.
    TooHigh,
}

impl Geofence {
    /// A box `min ≤ (x, y) ≤ max` under `max_altitude_m` (`f64::INFINITY`: no ceiling).
    pub fn new_box(
        min: [f64; 2],
        max: [f64; 2],
        max_altitude_m: f64,
    ) -> Result<Self, GeofenceError> {
        if !min.iter().chain(&max).all(|v| v.is_finite()) {
            return Err(GeofenceError::NotFinite { field: "box" });
        }
        if !(min[0] < max[0] && min[1] < max[1]) {
            return Err(GeofenceError::EmptyBox { min, max });
        }
        Self::with_ceiling(Area::Box { min, max }, max_altitude_m)
    }

    /// A polygon under `max_altitude_m` (`f64::INFINITY`: no ceiling).
    pub fn new_polygon(corners: Vec<[f64; 2]>, max_altitude_m: f64) -> Result<Self, GeofenceError> {
        if !corners.iter().flatten().all(|v| v.is_finite()) {
            return Err(GeofenceError::NotFinite { field: "polygon" });
        }
        if corners.len() < 3 || polygon_area(&corners).abs() < 1e-9 {
            return Err(GeofenceError::DegeneratePolygon {
                corners: corners.len(),
            });
        }
        Self::with_ceiling(Area::Polygon(corners), max_altitude_m)
    }

    fn with_ceiling(area: Area, max_altitude_m: f64) -> Result<Self, GeofenceError> {
        if max_altitude_m.is_nan() || max_altitude_m == f64::NEG_INFINITY {
            return Err(GeofenceError::NotFinite {
                field: "max_altitude_m",
            });
        }
        Ok(Self {
            area,
            max_altitude_m,
        })
    }

    /// The horizontal area.
    pub fn area(&self) -> &Area {
        &self.area
    }

    /// The ceiling, world z metres (`f64::INFINITY` if none).
    pub fn max_altitude_m(&self) -> f64 {
        self.max_altitude_m
    }

    /// Whether `(x, y)` lies in the area (a non-finite point does not).
    pub fn contains_xy(&self, x: f64, y: f64) -> bool {
        if !(x.is_finite() && y.is_finite()) {
            return false;
        }
        match &self.area {
            Area::Box { min, max } => {
                (min[0]..=max[0]).contains(&x) && (min[1]..=max[1]).contains(&y)
            }
            Area::Polygon(corners) => polygon_contains(corners, x, y),
        }
    }

    /// Whether world height `z` is above the ceiling (a NaN height is).
    pub fn above_ceiling(&self, z: f64) -> bool {
        z.is_nan() || z > self.max_altitude_m
    }

    /// How `p` breaks the fence, if it does (being outside is reported before being too high).
    pub fn violation(&self, p: [f64; 3]) -> Option<Violation> {
        if !self.contains_xy(p[0], p[1]) {
            Some(Violation::Outside)
        } else if self.above_ceiling(p[2]) {
            Some(Violation::TooHigh)
        } else {
            None
        }
    }

    /// Whether `p` is inside the area and not above the ceiling.
    pub fn contains(&self, p: [f64; 3]) -> bool {
        self.violation(p).is_none()
    }
}

/// Twice the signed area (shoelace formula).
fn polygon_area(corners: &[[f64; 2]]) -> f64 {
    let n = corners.len();
    (0..n)
        .map(|i| {
            let a = corners[i];
            let b = corners[(i + 1) % n];
            a[0] * b[1] - b[0] * a[1]
        })
        .sum()
}

/// Even-odd rule: count edge crossings of the ray from `(x, y)` towards `+x`.
fn polygon_contains(corners: &[[f64; 2]], x: f64, y: f64) -> bool {
    let n = corners.len();
    let mut inside = false;
    for i in 0..n {
        let a = corners[i];
        let b = corners[(i + 1) % n];
        if (a[1] > y) != (b[1] > y) {
            let x_cross = a[0] + (y - a[1]) * (b[0] - a[0]) / (b[1] - a[1]);
            if x < x_cross {
                inside = !inside;
            }
        }
    }
    inside
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_contains_its_boundary_and_ceiling() {
        let fence = Geofence::new_box([-1.0, -2.0], [3.0, 2.0], 2.5).unwrap();
        assert!(fence.contains([0.0, 0.0, 1.0]));
        assert!(fence.contains([3.0, 2.0, 2.5]), "boundary is inside");
        assert_eq!(fence.violation([3.01, 0.0, 0.0]), Some(Violation::Outside));
        assert_eq!(fence.violation([0.0, -2.5, 9.0]), Some(Violation::Outside));
        assert_eq!(fence.violation([0.0, 0.0, 2.6]), Some(Violation::TooHigh));
        assert_eq!(
            fence.violation([f64::NAN, 0.0, 0.0]),
            Some(Violation::Outside)
        );
    }

    #[test]
    fn concave_polygon_excludes_its_notch() {
        // An L: the unit square [0,2]² without its top-right quarter [1,2]×[1,2].
        let l = vec![
            [0.0, 0.0],
            [2.0, 0.0],
            [2.0, 1.0],
            [1.0, 1.0],
            [1.0, 2.0],
            [0.0, 2.0],
        ];
        let fence = Geofence::new_polygon(l.clone(), f64::INFINITY).unwrap();
        assert!(fence.contains_xy(0.5, 0.5));
        assert!(fence.contains_xy(1.5, 0.5));
        assert!(fence.contains_xy(0.5, 1.5));
        assert!(!fence.contains_xy(1.5, 1.5), "the notch");
        assert!(!fence.contains_xy(-0.1, 0.5));
        assert!(fence.contains([0.5, 0.5, 1e9]), "no ceiling");
        // Orientation does not matter.
        let mut rev = l;
        rev.reverse();
        let fence = Geofence::new_polygon(rev, 1.0).unwrap();
        assert!(fence.contains_xy(1.5, 0.5) && !fence.contains_xy(1.5, 1.5));
    }

    #[test]
    fn bad_fences_are_refused() {
        assert!(matches!(
            Geofence::new_box([1.0, 0.0], [1.0, 2.0], 3.0),
            Err(GeofenceError::EmptyBox { .. })
        ));
        assert!(matches!(
            Geofence::new_polygon(vec![[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]], 3.0),
            Err(GeofenceError::DegeneratePolygon { corners: 3 })
        ));
        assert!(matches!(
            Geofence::new_box([0.0, 0.0], [1.0, 1.0], f64::NAN),
            Err(GeofenceError::NotFinite {
                field: "max_altitude_m"
            })
        ));
    }
}
