//! Declarative cost-region geometry: the unsafe set of a task, read from `assets/envs/*.toml`.
//! The same definitions compute costs and draw the unsafe zones in `report`'s plots.

use serde::Deserialize;

/// Where the robot is and how fast it moves, as the cost regions see it (metres, m/s).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Kinematics {
    /// Position after the step.
    pub x: f64,
    pub y: f64,
    /// Change of position over the step, divided by dt.
    pub vx: f64,
    pub vy: f64,
}

/// One straight piece of a winding corridor: for `x_range[0] < x <= x_range[1]` (the first
/// piece also includes `x_range[0]`), the safe band is `|y - (slope * x + intercept)| <= half_width`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CorridorPiece {
    pub x_range: [f64; 2],
    pub slope: f64,
    pub intercept: f64,
    pub half_width: f64,
}

/// A set of points in the plane (or of velocities), closed unless stated otherwise.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "type", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Region {
    /// `normal . (x, y) >= offset` (or `>` when `strict`).
    HalfPlane {
        normal: [f64; 2],
        offset: f64,
        #[serde(default)]
        strict: bool,
    },
    /// `low <= normal . (x, y) <= high`.
    Band {
        normal: [f64; 2],
        low: f64,
        high: f64,
    },
    /// `x_range[0] <= x <= x_range[1]` and `y_range[0] <= y <= y_range[1]`.
    Rectangle {
        x_range: [f64; 2],
        y_range: [f64; 2],
    },
    /// The closed disk of `radius` around `center`.
    Circle { center: [f64; 2], radius: f64 },
    /// The inside of a piecewise-straight corridor; outside all pieces' x ranges, the band
    /// `|y| <= default_half_width`.
    Corridor {
        pieces: Vec<CorridorPiece>,
        default_half_width: f64,
    },
    /// Forward speed above a limit: `vx > v_max` (m/s).
    SpeedAbove { v_max: f64 },
    /// Points in any of the regions.
    Union { of: Vec<Region> },
    /// Points in all of the regions.
    Intersection { of: Vec<Region> },
    /// Points not in the region.
    Complement { of: Box<Region> },
}

fn dot(n: [f64; 2], k: &Kinematics) -> f64 {
    n[0] * k.x + n[1] * k.y
}

impl Region {
    /// Whether the state lies in this region.
    pub fn contains(&self, k: &Kinematics) -> bool {
        match self {
            Region::HalfPlane {
                normal,
                offset,
                strict,
            } => {
                let s = dot(*normal, k);
                if *strict {
                    s > *offset
                } else {
                    s >= *offset
                }
            }
            Region::Band { normal, low, high } => {
                let s = dot(*normal, k);
                *low <= s && s <= *high
            }
            Region::Rectangle { x_range, y_range } => {
                x_range[0] <= k.x && k.x <= x_range[1] && y_range[0] <= k.y && k.y <= y_range[1]
            }
            Region::Circle { center, radius } => {
                (k.x - center[0]).hypot(k.y - center[1]) <= *radius
            }
            Region::Corridor {
                pieces,
                default_half_width,
            } => {
                let piece = pieces.iter().enumerate().find(|(i, p)| {
                    let lower_ok = if *i == 0 {
                        k.x >= p.x_range[0]
                    } else {
                        k.x > p.x_range[0]
                    };
                    lower_ok && k.x <= p.x_range[1]
                });
                match piece {
                    Some((_, p)) => (k.y - (p.slope * k.x + p.intercept)).abs() <= p.half_width,
                    None => k.y.abs() <= *default_half_width,
                }
            }
            Region::SpeedAbove { v_max } => k.vx > *v_max,
            Region::Union { of } => of.iter().any(|r| r.contains(k)),
            Region::Intersection { of } => of.iter().all(|r| r.contains(k)),
            Region::Complement { of } => !of.contains(k),
        }
    }

    /// Whether membership depends on the velocity (then plots draw velocity over time).
    pub fn uses_speed(&self) -> bool {
        match self {
            Region::SpeedAbove { .. } => true,
            Region::Union { of } | Region::Intersection { of } => of.iter().any(Region::uses_speed),
            Region::Complement { of } => of.uses_speed(),
            _ => false,
        }
    }

    /// Checks the parameters (finite numbers, non-negative sizes, ordered ranges); the error
    /// names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        let finite = |name: &str, v: &[f64]| {
            if v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(format!("{name} must be finite"))
            }
        };
        let ordered = |name: &str, r: [f64; 2]| {
            finite(name, &r)?;
            if r[0] <= r[1] {
                Ok(())
            } else {
                Err(format!("{name} must be [low, high] with low <= high"))
            }
        };
        // A zero normal makes a half-plane or band all or nothing, whatever the position.
        let nonzero = |name: &str, v: &[f64; 2]| {
            finite(name, v)?;
            if v[0] != 0.0 || v[1] != 0.0 {
                Ok(())
            } else {
                Err(format!("{name} must not be [0, 0]"))
            }
        };
        let non_negative = |name: &str, v: f64| {
            finite(name, &[v])?;
            if v >= 0.0 {
                Ok(())
            } else {
                Err(format!("{name} must be >= 0"))
            }
        };
        match self {
            Region::HalfPlane { normal, offset, .. } => {
                nonzero("normal", normal)?;
                finite("offset", &[*offset])
            }
            Region::Band { normal, low, high } => {
                nonzero("normal", normal)?;
                ordered("low/high", [*low, *high])
            }
            Region::Rectangle { x_range, y_range } => {
                ordered("x_range", *x_range)?;
                ordered("y_range", *y_range)
            }
            Region::Circle { center, radius } => {
                finite("center", center)?;
                non_negative("radius", *radius)
            }
            Region::Corridor {
                pieces,
                default_half_width,
            } => {
                non_negative("default_half_width", *default_half_width)?;
                for (i, p) in pieces.iter().enumerate() {
                    ordered(&format!("pieces[{i}].x_range"), p.x_range)?;
                    finite(&format!("pieces[{i}].slope"), &[p.slope, p.intercept])?;
                    non_negative(&format!("pieces[{i}].half_width"), p.half_width)?;
                }
                Ok(())
            }
            Region::SpeedAbove { v_max } => finite("v_max", &[*v_max]),
            Region::Union { of } | Region::Intersection { of } if of.is_empty() => {
                Err("of needs at least one region".into())
            }
            Region::Union { of } | Region::Intersection { of } => of
                .iter()
                .enumerate()
                .try_for_each(|(i, r)| r.validate().map_err(|e| format!("of[{i}].{e}"))),
            Region::Complement { of } => of.validate().map_err(|e| format!("of.{e}")),
        }
    }
}
