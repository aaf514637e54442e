//! R2R-style instructions written from a path: its rooms, turns and landmarks.
//!
//! An instruction is first planned as a list of [`Step`]s that are facts about the path (it
//! leaves the kitchen, turns left into the hallway, passes within [`PASS_M`] of the brown
//! cabinet, stops within [`NEAR_M`] of the teal bed), then rendered in words with seeded
//! phrasing: several templates and synonyms for each step. Only what the geometry supports is
//! said: a heading change at a doorway is named only when it is clearly a turn (see
//! [`Turn::classify`]), a landmark only when the path passes near it, an object only by a
//! description that is unique in its room.
//!
//! [`PathGeometry`] is the analysis the plan is made from (the rooms the path runs through, in
//! order, and the headings around each doorway crossing), public so tests can check plans
//! against it.

use serde::{Deserialize, Serialize};

use crate::rng::Rng;
use crate::world::{Object, Scene};

/// The spacing of the dense samples a path is analysed at.
pub const SAMPLE_M: f64 = 0.05;
/// A landmark is passed when the path comes this close to its footprint.
pub const PASS_M: f64 = 0.75;
/// A stop is next to an object when the goal is this close to its footprint.
pub const NEAR_M: f64 = 0.8;
/// Room runs shorter than this (a sample on a doorway's wall line) merge into their neighbours.
const MIN_RUN_M: f64 = 0.15;
/// How far before and after a doorway crossing the headings of a turn are measured.
const TURN_REACH_M: f64 = 1.5;
/// How far along the path the initial direction is measured.
const START_REACH_M: f64 = 1.0;

/// A change of heading.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Turn {
    /// Within 25° of straight on.
    Straight,
    /// 50°–145° counter-clockwise.
    Left,
    /// 50°–145° clockwise.
    Right,
    /// More than 160° either way.
    Around,
}

impl Turn {
    /// The turn a signed heading change (radians, counter-clockwise positive, in `[−π, π]`) is,
    /// or `None` in the bands between (25°–50°, 145°–160°), where a word would be arguable.
    pub fn classify(delta_rad: f64) -> Option<Turn> {
        let deg = delta_rad.to_degrees();
        let abs = deg.abs();
        if abs < 25.0 {
            Some(Turn::Straight)
        } else if (50.0..=145.0).contains(&abs) {
            Some(if deg > 0.0 { Turn::Left } else { Turn::Right })
        } else if abs > 160.0 {
            Some(Turn::Around)
        } else {
            None
        }
    }
}

/// The signed angle from direction `a` to direction `b`, in `[−π, π]`.
pub fn signed_angle(a: [f64; 2], b: [f64; 2]) -> f64 {
    let cross = a[0] * b[1] - a[1] * b[0];
    let dot = a[0] * b[0] + a[1] * b[1];
    cross.atan2(dot)
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// A stretch of a path inside one room.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoomRun {
    /// The room's id.
    pub room: String,
    /// The first dense sample in it.
    pub first: usize,
    /// The last dense sample in it.
    pub last: usize,
}

/// A path resampled densely, with the rooms it runs through.
#[derive(Debug, Clone, PartialEq)]
pub struct PathGeometry {
    /// Samples every [`SAMPLE_M`] (and every polyline vertex), from the start to the goal.
    pub samples: Vec<[f64; 2]>,
    /// The arc length at each sample.
    pub arc_m: Vec<f64>,
    /// The rooms along the path, in order; consecutive runs are different rooms.
    pub runs: Vec<RoomRun>,
}

impl PathGeometry {
    /// Analyses a polyline; `None` when a sample lies outside every room or the path is empty.
    pub fn new(scene: &Scene, path: &[[f64; 2]]) -> Option<Self> {
        let first = *path.first()?;
        let mut samples = vec![first];
        let mut arc_m = vec![0.0];
        for w in path.windows(2) {
            let length = dist(w[0], w[1]);
            let n = (length / SAMPLE_M).ceil().max(1.0) as usize;
            let base = *arc_m.last()?;
            for k in 1..=n {
                let t = k as f64 / n as f64;
                samples.push([
                    w[0][0] + (w[1][0] - w[0][0]) * t,
                    w[0][1] + (w[1][1] - w[0][1]) * t,
                ]);
                arc_m.push(base + length * t);
            }
        }
        let mut labels = Vec::with_capacity(samples.len());
        for p in &samples {
            labels.push(scene.room_at(*p)?.id.clone());
        }
        let mut runs: Vec<RoomRun> = Vec::new();
        for (i, label) in labels.iter().enumerate() {
            match runs.last_mut() {
                Some(run) if &run.room == label => run.last = i,
                _ => runs.push(RoomRun {
                    room: label.clone(),
                    first: i,
                    last: i,
                }),
            }
        }
        // Merge slivers (a sample exactly on a shared wall line) into the run before them.
        let mut merged: Vec<RoomRun> = Vec::new();
        for (k, run) in runs.iter().enumerate() {
            let long = arc_m[run.last] - arc_m[run.first] >= MIN_RUN_M;
            let edge = k == 0 || k + 1 == runs.len();
            match merged.last_mut() {
                Some(prev) if !long && !edge => prev.last = run.last,
                Some(prev) if prev.room == run.room => prev.last = run.last,
                _ => merged.push(run.clone()),
            }
        }
        Some(Self {
            samples,
            arc_m,
            runs: merged,
        })
    }

    /// The path length.
    pub fn length_m(&self) -> f64 {
        self.arc_m.last().copied().unwrap_or(0.0)
    }

    /// The sample at arc length `s` (clamped), the first at or after it.
    pub fn at(&self, s: f64) -> [f64; 2] {
        let i = self.arc_m.partition_point(|&a| a < s);
        self.samples[i.min(self.samples.len() - 1)]
    }

    /// The heading change at the entry of run `k` (k ≥ 1): from the direction over the
    /// [`TURN_REACH_M`] before the crossing to the direction over the [`TURN_REACH_M`] after it
    /// (clamped to the path).
    pub fn turn_into(&self, k: usize) -> f64 {
        let c = self.runs[k].first;
        let sc = self.arc_m[c];
        let before = self.at(sc - TURN_REACH_M);
        let after = self.at(sc + TURN_REACH_M);
        let crossing = self.samples[c];
        signed_angle(sub(crossing, before), sub(after, crossing))
    }

    /// The heading change from a start heading to the path's initial direction.
    pub fn turn_at_start(&self, yaw_rad: f64) -> f64 {
        let dir = sub(self.at(START_REACH_M), self.samples[0]);
        signed_angle([yaw_rad.cos(), yaw_rad.sin()], dir)
    }

    /// The closest approach of the samples `first..=last` to an object's footprint, and where.
    pub fn closest_approach(&self, object: &Object, first: usize, last: usize) -> (f64, usize) {
        let rect = object.footprint();
        (first..=last)
            .map(|i| (rect.distance_to(self.samples[i]), i))
            .fold(
                (f64::INFINITY, first),
                |best, x| if x.0 < best.0 { x } else { best },
            )
    }
}

/// An object as an instruction names it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObjectRef {
    /// Its id in the scene.
    pub id: String,
    /// What it is ("coffee table").
    pub label: String,
    /// Its colour name ("dark brown").
    pub colour: String,
    /// The room it stands in.
    pub room: String,
    /// Whether the instruction says its colour (always when the label alone is ambiguous in its
    /// room).
    pub with_colour: bool,
}

impl ObjectRef {
    /// "the teal bed" or "the bed" ("TV" for the label "tv").
    pub fn phrase(&self) -> String {
        let label = if self.label == "tv" {
            "TV"
        } else {
            &self.label
        };
        if self.with_colour {
            format!("the {} {label}", self.colour)
        } else {
            format!("the {label}")
        }
    }
}

/// A room as an instruction names it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RoomRef {
    /// Its id.
    pub id: String,
    /// Its name ("living room").
    pub name: String,
}

/// One fact about a path that an instruction states.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "step", rename_all = "snake_case")]
pub enum Step {
    /// Turn on the spot before setting off.
    Orient {
        /// Which way (never straight).
        turn: Turn,
    },
    /// Walk past a landmark in the current room.
    Pass {
        /// The landmark.
        object: ObjectRef,
    },
    /// Leave the start room.
    Exit {
        /// The room.
        room: RoomRef,
    },
    /// Enter the next room along the path, turning (when clearly) at its doorway.
    Enter {
        /// The room.
        room: RoomRef,
        /// The turn, if it is clear.
        turn: Option<Turn>,
    },
    /// Cross the room just entered and leave it on the far side.
    Through {
        /// The room.
        room: RoomRef,
    },
    /// Stop next to an object.
    StopNear {
        /// The object.
        object: ObjectRef,
    },
    /// Stop inside a room.
    StopIn {
        /// The room.
        room: RoomRef,
    },
    /// Find an object in a room (object-goal instructions).
    Find {
        /// The object.
        object: ObjectRef,
        /// Its room.
        room: RoomRef,
    },
}

/// What an episode's goal is.
#[derive(Debug, Clone, Copy)]
pub enum Target<'a> {
    /// Stop next to this object.
    Object(&'a Object),
    /// Stop inside this room.
    Room(&'a str),
    /// Find this object (object-goal: the instruction names only the object and its room).
    Find(&'a Object),
}

/// Whether `object` can be named unambiguously in its room, and whether its label alone does.
/// `None`: another object in the room has the same label and colour.
pub fn describe(scene: &Scene, object: &Object) -> Option<bool> {
    let same_label = |o: &&Object| o.id != object.id && o.label == object.label;
    let mut others = scene.objects_in(&object.room).filter(same_label);
    let mut label_unique = true;
    for other in others.by_ref() {
        label_unique = false;
        if other.colour.name == object.colour.name {
            return None;
        }
    }
    Some(label_unique)
}

fn object_ref(scene: &Scene, object: &Object, rng: &mut Rng) -> Option<ObjectRef> {
    let label_unique = describe(scene, object)?;
    Some(ObjectRef {
        id: object.id.clone(),
        label: object.label.clone(),
        colour: object.colour.name.clone(),
        room: object.room.clone(),
        with_colour: !label_unique || rng.chance(0.7),
    })
}

fn room_ref(scene: &Scene, id: &str) -> Option<RoomRef> {
    scene.room(id).map(|room| RoomRef {
        id: room.id.clone(),
        name: room.name.clone(),
    })
}

/// Whether an object can serve as a landmark (rugs are flat and not worth naming).
fn landmark_worthy(object: &Object) -> bool {
    object.label != "rug" && object.parts.iter().any(|g| g.collides)
}

/// The nearest nameable landmark the path passes in run `k`, if any: an object of that room,
/// not `exclude`, within [`PASS_M`] of the run, its closest approach not in the last metre of
/// the path (that would be arriving, not passing).
fn landmark(
    scene: &Scene,
    geometry: &PathGeometry,
    k: usize,
    exclude: Option<&str>,
    rng: &mut Rng,
) -> Option<ObjectRef> {
    let run = &geometry.runs[k];
    let end = geometry.length_m();
    let mut best: Option<(&Object, f64)> = None;
    for object in scene.objects_in(&run.room) {
        if Some(object.id.as_str()) == exclude || !landmark_worthy(object) {
            continue;
        }
        if describe(scene, object).is_none() {
            continue;
        }
        let (d, at) = geometry.closest_approach(object, run.first, run.last);
        if d <= PASS_M && geometry.arc_m[at] < end - 1.0 && best.is_none_or(|(_, bd)| d < bd) {
            best = Some((object, d));
        }
    }
    best.and_then(|(object, _)| object_ref(scene, object, rng))
}

/// Plans the steps of an instruction for a path from a start heading to a target; `None` when
/// the target cannot be named unambiguously or the path leaves the rooms.
pub fn plan(
    scene: &Scene,
    path: &[[f64; 2]],
    start_yaw_rad: f64,
    target: Target<'_>,
    rng: &mut Rng,
) -> Option<Vec<Step>> {
    let geometry = PathGeometry::new(scene, path)?;
    if let Target::Find(object) = target {
        let object = object_ref(scene, object, rng)?;
        let room = room_ref(scene, &object.room)?;
        return Some(vec![Step::Find { object, room }]);
    }
    let mut steps = Vec::new();
    if let Some(turn) = Turn::classify(geometry.turn_at_start(start_yaw_rad))
        && turn != Turn::Straight
    {
        steps.push(Step::Orient { turn });
    }
    let exclude = match target {
        Target::Object(o) => Some(o.id.as_str()),
        _ => None,
    };
    for k in 0..geometry.runs.len() {
        let room = room_ref(scene, &geometry.runs[k].room)?;
        if k > 0 {
            let turn = Turn::classify(geometry.turn_into(k));
            steps.push(Step::Enter { room, turn });
        }
        let intermediate = k > 0 && k + 1 < geometry.runs.len();
        if rng.chance(0.8)
            && let Some(object) = landmark(scene, &geometry, k, exclude, rng)
        {
            steps.push(Step::Pass { object });
        } else if intermediate && rng.chance(0.6) {
            steps.push(Step::Through {
                room: room_ref(scene, &geometry.runs[k].room)?,
            });
        }
        if k == 0 && geometry.runs.len() > 1 {
            steps.push(Step::Exit {
                room: room_ref(scene, &geometry.runs[0].room)?,
            });
        }
    }
    steps.push(match target {
        Target::Object(object) => Step::StopNear {
            object: object_ref(scene, object, rng)?,
        },
        Target::Room(id) => Step::StopIn {
            room: room_ref(scene, id)?,
        },
        Target::Find(_) => return None,
    });
    Some(steps)
}

fn pick<'a>(rng: &mut Rng, options: &[&'a str]) -> &'a str {
    rng.pick(options).copied().unwrap_or_default()
}

fn capitalise(text: &str) -> String {
    let mut chars = text.chars();
    chars.next().map_or_else(String::new, |c| {
        c.to_uppercase().collect::<String>() + chars.as_str()
    })
}

fn turn_words(turn: Turn, rng: &mut Rng) -> &'static str {
    match turn {
        Turn::Left => pick(rng, &["turn left", "make a left", "go left"]),
        Turn::Right => pick(rng, &["turn right", "make a right", "go right"]),
        Turn::Around => pick(rng, &["turn around", "turn back"]),
        Turn::Straight => pick(rng, &["go straight", "continue straight"]),
    }
}

fn walk(rng: &mut Rng) -> &'static str {
    pick(rng, &["walk", "go", "head", "move"])
}

/// Renders planned steps as an instruction with seeded phrasing.
pub fn render(steps: &[Step], rng: &mut Rng) -> String {
    let mut sentences: Vec<String> = Vec::new();
    let mut clauses: Vec<String> = Vec::new();
    let flush = |clauses: &mut Vec<String>, sentences: &mut Vec<String>| {
        if !clauses.is_empty() {
            let text = match clauses.split_last() {
                Some((last, rest)) if rest.len() >= 2 => format!("{}, and {last}", rest.join(", ")),
                // "Turn left and enter the hallway, then walk past the lamp".
                Some((last, [first])) if first.contains(" and ") => format!("{first}, then {last}"),
                _ => clauses.join(" and "),
            };
            sentences.push(capitalise(&text) + ".");
            clauses.clear();
        }
    };
    let mut after_exit = false;
    for (i, step) in steps.iter().enumerate() {
        let was_after_exit = std::mem::take(&mut after_exit);
        match step {
            Step::Orient { turn } => clauses.push(
                match turn {
                    Turn::Left => pick(rng, &["turn left", "turn to your left"]),
                    Turn::Right => pick(rng, &["turn right", "turn to your right"]),
                    Turn::Around | Turn::Straight => pick(rng, &["turn around", "turn back"]),
                }
                .to_owned(),
            ),
            Step::Pass { object } => {
                let verb = walk(rng);
                let prep = pick(rng, &["past", "past", "by"]);
                clauses.push(format!("{verb} {prep} {}", object.phrase()));
            }
            Step::Exit { room } => {
                let verb = pick(rng, &["exit", "leave", "walk out of", "go out of"]);
                clauses.push(format!("{verb} the {}", room.name));
                after_exit = true;
            }
            Step::Enter { room, turn } => {
                let merge = was_after_exit && clauses.len() == 1;
                if !merge {
                    flush(&mut clauses, &mut sentences);
                }
                let text = match turn {
                    Some(t @ (Turn::Left | Turn::Right | Turn::Around)) => {
                        let into = if merge {
                            "into"
                        } else {
                            pick(rng, &["into", "and enter"])
                        };
                        format!("{} {into} the {}", turn_words(*t, rng), room.name)
                    }
                    Some(Turn::Straight) => {
                        format!("{} straight into the {}", walk(rng), room.name)
                    }
                    None => {
                        let verb = pick(rng, &["enter", "go into", "walk into", "head into"]);
                        format!("{verb} the {}", room.name)
                    }
                };
                clauses.push(text);
            }
            Step::Through { .. } => {
                let verb = pick(rng, &["walk", "go", "continue", "head"]);
                clauses.push(format!("{verb} through it"));
            }
            Step::StopNear { object } => {
                let text = if rng.chance(0.3) {
                    let verb = pick(rng, &["walk", "go", "continue"]);
                    let reach = pick(rng, &["reach", "get to", "are next to"]);
                    format!("{verb} until you {reach} {} and stop", object.phrase())
                } else {
                    let verb = pick(rng, &["stop", "wait", "halt"]);
                    let prep = pick(rng, &["next to", "near", "by", "beside"]);
                    format!("{verb} {prep} {}", object.phrase())
                };
                if clauses.len() > 1 {
                    flush(&mut clauses, &mut sentences);
                }
                clauses.push(text);
            }
            Step::StopIn { room } => {
                let verb = pick(rng, &["stop", "wait"]);
                // Right after entering the room, "there" says it without repeating its name.
                let just_entered = i > 0
                    && matches!(&steps[i - 1], Step::Enter { room: entered, .. } if entered == room);
                if clauses.len() > 1 {
                    flush(&mut clauses, &mut sentences);
                }
                if just_entered && !clauses.is_empty() {
                    clauses.push(format!("{verb} there"));
                } else {
                    let prep = pick(rng, &["in", "inside", "once you are in"]);
                    clauses.push(format!("{verb} {prep} the {}", room.name));
                }
            }
            Step::Find { object, room } => {
                let template = rng.below(4);
                let o = object.phrase();
                let r = &room.name;
                clauses.push(match template {
                    0 => format!("find {o} in the {r}"),
                    1 => format!("go to {o} in the {r}"),
                    2 => format!("look for {o} in the {r} and stop next to it"),
                    _ => format!("{} to the {r} and find {o}", walk(rng)),
                });
            }
        }
    }
    flush(&mut clauses, &mut sentences);
    sentences.join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turns_are_named_only_when_clear() {
        let t = |deg: f64| Turn::classify(deg.to_radians());
        assert_eq!(t(0.0), Some(Turn::Straight));
        assert_eq!(t(-24.0), Some(Turn::Straight));
        assert_eq!(t(30.0), None);
        assert_eq!(t(90.0), Some(Turn::Left));
        assert_eq!(t(-90.0), Some(Turn::Right));
        assert_eq!(t(150.0), None);
        assert_eq!(t(-175.0), Some(Turn::Around));
        // Counter-clockwise is left (z up): from +x to +y.
        assert!((signed_angle([1.0, 0.0], [0.0, 1.0]) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn rendering_says_each_step_and_nothing_else() {
        let room = |id: &str, name: &str| RoomRef {
            id: id.to_owned(),
            name: name.to_owned(),
        };
        let sofa = ObjectRef {
            id: "obj:sofa:0".to_owned(),
            label: "sofa".to_owned(),
            colour: "green".to_owned(),
            room: "living_room_0".to_owned(),
            with_colour: true,
        };
        let steps = vec![
            Step::Orient { turn: Turn::Around },
            Step::Exit {
                room: room("kitchen_0", "kitchen"),
            },
            Step::Enter {
                room: room("hallway_0", "hallway"),
                turn: Some(Turn::Left),
            },
            Step::Enter {
                room: room("living_room_0", "living room"),
                turn: None,
            },
            Step::StopNear { object: sofa },
        ];
        for seed in 0..50 {
            let text = render(&steps, &mut Rng::new(seed));
            let lower = text.to_lowercase();
            assert!(
                text.starts_with(char::is_uppercase) && text.ends_with('.'),
                "{text}"
            );
            let k = lower.find("kitchen").unwrap();
            let h = lower.find("hallway").unwrap();
            let l = lower.find("living room").unwrap();
            let s = lower.find("the green sofa").unwrap();
            assert!(k < h && h < l && l < s, "{text}");
            assert_eq!(lower.matches("left").count(), 1, "{text}");
            assert!(!lower.contains("right"), "{text}");
        }
    }
}
