//! The model's replies: the step answer (reasoning, updated checklist, and `stop` or a move
//! `{view, u, v}`) and the checklist answer of the first call, parsed strictly with errors
//! precise enough to be sent back to the model verbatim.
//!
//! Parsing takes the whole reply as JSON if it is; otherwise the first balanced JSON object in
//! it (a reply wrapped in prose or a code fence). Then every field is checked by hand, so an
//! error names the field path (`action.u`) and what was wrong with it.

use std::fmt;

use serde_json::{Map, Value, json};

/// Largest normalised coordinate.
pub const UV_MAX: f64 = 1000.0;

/// Which image a move refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ViewRef {
    /// The bird's-eye view.
    Bev,
    /// Ego view 0..=3.
    Ego(u8),
}

impl fmt::Display for ViewRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Bev => f.write_str("bev"),
            Self::Ego(i) => write!(f, "{i}"),
        }
    }
}

/// A move: a point `(u, v)` in `[0, 1000]²` of one image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Move {
    /// The image.
    pub view: ViewRef,
    /// Horizontal coordinate (0 = left edge, 1000 = right edge).
    pub u: f64,
    /// Vertical coordinate (0 = top edge, 1000 = bottom edge).
    pub v: f64,
}

/// What the model decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// The goal is reached: end the episode.
    Stop,
    /// Go to a point of an image.
    Move(Move),
}

impl fmt::Display for Action {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Stop => f.write_str("stop"),
            Self::Move(m) => write!(f, "move to ({:.0}, {:.0}) in view {}", m.u, m.v, m.view),
        }
    }
}

/// One checklist entry.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChecklistItem {
    /// Whether it is done.
    pub done: bool,
    /// What it says.
    pub text: String,
}

impl fmt::Display for ChecklistItem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[{}] {}", if self.done { "x" } else { " " }, self.text)
    }
}

/// A parsed step answer.
#[derive(Debug, Clone, PartialEq)]
pub struct StepAnswer {
    /// The model's reasoning.
    pub reasoning: String,
    /// The updated checklist.
    pub checklist: Vec<ChecklistItem>,
    /// The decision.
    pub action: Action,
}

/// What was wrong with a reply. The `Display` text is written to be sent back to the model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AnswerError {
    /// Nothing but whitespace.
    #[error("the reply is empty")]
    Empty,
    /// No `{` anywhere.
    #[error("the reply contains no JSON object (it begins {excerpt:?})")]
    NotJson {
        /// The first characters of the reply.
        excerpt: String,
    },
    /// A JSON object that is never closed.
    #[error(
        "the reply is truncated: the JSON object that starts at character {start} is not closed"
    )]
    Truncated {
        /// Character offset of its opening brace.
        start: usize,
    },
    /// Text that looks like a JSON object but does not parse.
    #[error("the reply's JSON is invalid at line {line}, column {column}: {message}")]
    InvalidJson {
        /// Line (1-based) within the object.
        line: usize,
        /// Column (1-based).
        column: usize,
        /// What the JSON parser said.
        message: String,
    },
    /// JSON that is not an object.
    #[error("the reply's JSON is {found}, not an object")]
    NotAnObject {
        /// What it is.
        found: &'static str,
    },
    /// A required field is absent.
    #[error("field `{field}` is missing")]
    MissingField {
        /// Its path.
        field: String,
    },
    /// A field of the wrong JSON type.
    #[error("field `{field}` must be {expected}, got {found}")]
    WrongType {
        /// Its path.
        field: String,
        /// What it must be.
        expected: &'static str,
        /// What it is (the value, shortened).
        found: String,
    },
    /// A coordinate outside `[0, 1000]`.
    #[error("field `{field}` is {value}, it must be between 0 and 1000")]
    OutOfRange {
        /// Its path.
        field: String,
        /// The value.
        value: f64,
    },
    /// A view that is neither `"bev"` nor 0..=3.
    #[error("field `{field}` is {found}; it must be \"bev\" or one of the ego view ids 0, 1, 2, 3")]
    BadView {
        /// Its path.
        field: String,
        /// The value given.
        found: String,
    },
    /// More candidates than asked for.
    #[error("`candidates` holds {count} moves; propose at most {max}")]
    TooManyCandidates {
        /// How many were given.
        count: usize,
        /// The limit.
        max: usize,
    },
    /// An action kind that is neither `"move"` nor `"stop"`.
    #[error("field `action.kind` is {found}; it must be \"move\" or \"stop\"")]
    BadKind {
        /// The value given.
        found: String,
    },
}

impl AnswerError {
    /// The message that goes back to the model for a retry.
    pub fn feedback(&self) -> String {
        format!(
            "Your previous reply could not be used: {self}. Reply again with exactly one JSON \
             object in the required format and nothing else."
        )
    }
}

fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

fn short(v: &Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 40 {
        let cut: String = s.chars().take(40).collect();
        format!("{cut}…")
    } else {
        s
    }
}

/// The JSON object in `text`: all of it if it parses, else the first balanced `{…}`.
pub fn extract_object(text: &str) -> Result<Map<String, Value>, AnswerError> {
    let trimmed = text.trim();
    if trimmed.is_empty() {
        return Err(AnswerError::Empty);
    }
    let value = match serde_json::from_str::<Value>(trimmed) {
        Ok(v) => v,
        Err(_) => parse_embedded(trimmed)?,
    };
    match value {
        Value::Object(m) => Ok(m),
        other => Err(AnswerError::NotAnObject {
            found: kind_of(&other),
        }),
    }
}

fn parse_embedded(text: &str) -> Result<Value, AnswerError> {
    let Some(start) = text.find('{') else {
        return Err(AnswerError::NotJson {
            excerpt: text.chars().take(60).collect(),
        });
    };
    let mut depth = 0usize;
    let mut in_string = false;
    let mut escaped = false;
    let mut end = None;
    for (i, c) in text[start..].char_indices() {
        if in_string {
            match (escaped, c) {
                (true, _) => escaped = false,
                (false, '\\') => escaped = true,
                (false, '"') => in_string = false,
                _ => {}
            }
            continue;
        }
        match c {
            '"' => in_string = true,
            '{' => depth += 1,
            '}' => {
                depth -= 1;
                if depth == 0 {
                    end = Some(start + i + 1);
                    break;
                }
            }
            _ => {}
        }
    }
    let start_chars = text[..start].chars().count();
    let Some(end) = end else {
        return Err(AnswerError::Truncated { start: start_chars });
    };
    serde_json::from_str(&text[start..end]).map_err(|e| AnswerError::InvalidJson {
        line: e.line(),
        column: e.column(),
        message: e.to_string(),
    })
}

fn field<'a>(
    obj: &'a Map<String, Value>,
    path: &str,
    name: &str,
) -> Result<&'a Value, AnswerError> {
    obj.get(name).ok_or_else(|| AnswerError::MissingField {
        field: join(path, name),
    })
}

fn join(path: &str, name: &str) -> String {
    if path.is_empty() {
        name.to_owned()
    } else {
        format!("{path}.{name}")
    }
}

fn string(v: &Value, path: String) -> Result<String, AnswerError> {
    v.as_str().map(str::to_owned).ok_or(AnswerError::WrongType {
        field: path,
        expected: "a string",
        found: short(v),
    })
}

fn coordinate(obj: &Map<String, Value>, at: &str, name: &str) -> Result<f64, AnswerError> {
    let v = field(obj, at, name)?;
    let path = join(at, name);
    let x = v.as_f64().ok_or_else(|| AnswerError::WrongType {
        field: path.clone(),
        expected: "a number from 0 to 1000",
        found: short(v),
    })?;
    if !(0.0..=UV_MAX).contains(&x) {
        return Err(AnswerError::OutOfRange {
            field: path,
            value: x,
        });
    }
    Ok(x)
}

fn view(v: &Value, path: &str) -> Result<ViewRef, AnswerError> {
    let bad = || AnswerError::BadView {
        field: path.to_owned(),
        found: short(v),
    };
    match v {
        Value::String(s) => {
            let s = s.trim();
            if s.eq_ignore_ascii_case("bev") {
                Ok(ViewRef::Bev)
            } else {
                match s.parse::<u8>() {
                    Ok(i) if i <= 3 => Ok(ViewRef::Ego(i)),
                    _ => Err(bad()),
                }
            }
        }
        Value::Number(n) => match n.as_f64() {
            Some(x) if x.fract() == 0.0 && (0.0..=3.0).contains(&x) => Ok(ViewRef::Ego(x as u8)),
            _ => Err(bad()),
        },
        _ => Err(bad()),
    }
}

fn checklist(v: &Value, path: &str) -> Result<Vec<ChecklistItem>, AnswerError> {
    let items = v.as_array().ok_or_else(|| AnswerError::WrongType {
        field: path.to_owned(),
        expected: "an array",
        found: short(v),
    })?;
    items
        .iter()
        .enumerate()
        .map(|(i, item)| {
            let p = format!("{path}[{i}]");
            match item {
                Value::Object(o) => {
                    let done = field(o, &p, "done")?;
                    let done = done.as_bool().ok_or_else(|| AnswerError::WrongType {
                        field: join(&p, "done"),
                        expected: "true or false",
                        found: short(done),
                    })?;
                    let text = string(field(o, &p, "item")?, join(&p, "item"))?;
                    Ok(ChecklistItem { done, text })
                }
                // Also take "[x] text" / "[ ] text" and plain strings (not done).
                Value::String(s) => Ok(parse_checklist_line(s)),
                other => Err(AnswerError::WrongType {
                    field: p,
                    expected: "an object {\"done\": bool, \"item\": string}",
                    found: short(other),
                }),
            }
        })
        .collect()
}

/// `"[x] text"` → done, `"[ ] text"` → not done, anything else → not done, as is.
pub fn parse_checklist_line(s: &str) -> ChecklistItem {
    let t = s.trim();
    for (prefix, done) in [("[x]", true), ("[X]", true), ("[ ]", false), ("[]", false)] {
        if let Some(rest) = t.strip_prefix(prefix) {
            return ChecklistItem {
                done,
                text: rest.trim().to_owned(),
            };
        }
    }
    ChecklistItem {
        done: false,
        text: t.to_owned(),
    }
}

/// Parses a step answer (see the module docs).
pub fn parse_step_answer(text: &str) -> Result<StepAnswer, AnswerError> {
    let obj = extract_object(text)?;
    let reasoning = string(field(&obj, "", "reasoning")?, "reasoning".to_owned())?;
    let checklist = checklist(field(&obj, "", "checklist")?, "checklist")?;
    let action_v = field(&obj, "", "action")?;
    let action_obj = action_v.as_object().ok_or_else(|| AnswerError::WrongType {
        field: "action".to_owned(),
        expected: "an object",
        found: short(action_v),
    })?;
    let kind_v = field(action_obj, "action", "kind")?;
    let kind = kind_v.as_str().ok_or_else(|| AnswerError::BadKind {
        found: short(kind_v),
    })?;
    let action = match kind.trim().to_ascii_lowercase().as_str() {
        "stop" => Action::Stop,
        "move" => Action::Move(Move {
            view: view(field(action_obj, "action", "view")?, "action.view")?,
            u: coordinate(action_obj, "action", "u")?,
            v: coordinate(action_obj, "action", "v")?,
        }),
        _ => {
            return Err(AnswerError::BadKind {
                found: short(kind_v),
            });
        }
    };
    Ok(StepAnswer {
        reasoning,
        checklist,
        action,
    })
}

/// One proposed move of the counterfactual first turn.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    /// The move.
    pub mv: Move,
    /// What the model expects there.
    pub why: String,
}

/// The first turn of a counterfactual step: up to K candidate moves, or `stop`.
#[derive(Debug, Clone, PartialEq)]
pub struct Proposal {
    /// The model's reasoning.
    pub reasoning: String,
    /// The updated checklist.
    pub checklist: Vec<ChecklistItem>,
    /// The candidates; empty when the model stops.
    pub candidates: Vec<Candidate>,
    /// The model stops without rollouts.
    pub stop: bool,
}

/// Parses the first turn of a counterfactual step: `{"reasoning", "checklist", "candidates":
/// [{"view", "u", "v", "why"}, …]}` with 1 to `max` candidates, or the step answer's
/// `"action": {"kind": "stop"}` instead of `candidates`.
pub fn parse_proposal(text: &str, max: usize) -> Result<Proposal, AnswerError> {
    let obj = extract_object(text)?;
    let reasoning = string(field(&obj, "", "reasoning")?, "reasoning".to_owned())?;
    let checklist = checklist(field(&obj, "", "checklist")?, "checklist")?;
    if !obj.contains_key("candidates")
        && let Some(action) = obj.get("action")
    {
        let kind = action.get("kind");
        if kind
            .and_then(Value::as_str)
            .is_some_and(|k| k.trim().eq_ignore_ascii_case("stop"))
        {
            return Ok(Proposal {
                reasoning,
                checklist,
                candidates: Vec::new(),
                stop: true,
            });
        }
        return Err(AnswerError::MissingField {
            field: "candidates".to_owned(),
        });
    }
    let list_v = field(&obj, "", "candidates")?;
    let list = list_v.as_array().ok_or_else(|| AnswerError::WrongType {
        field: "candidates".to_owned(),
        expected: "an array",
        found: short(list_v),
    })?;
    if list.is_empty() {
        return Err(AnswerError::WrongType {
            field: "candidates".to_owned(),
            expected: "a non-empty array (or \"action\": {\"kind\": \"stop\"})",
            found: "[]".to_owned(),
        });
    }
    if list.len() > max {
        return Err(AnswerError::TooManyCandidates {
            count: list.len(),
            max,
        });
    }
    let mut candidates = Vec::with_capacity(list.len());
    for (i, c) in list.iter().enumerate() {
        let at = format!("candidates[{i}]");
        let o = c.as_object().ok_or_else(|| AnswerError::WrongType {
            field: at.clone(),
            expected: "an object {\"view\", \"u\", \"v\", \"why\"}",
            found: short(c),
        })?;
        let mv = Move {
            view: view(field(o, &at, "view")?, &join(&at, "view"))?,
            u: coordinate(o, &at, "u")?,
            v: coordinate(o, &at, "v")?,
        };
        let why = match o.get("why") {
            Some(w) => string(w, join(&at, "why"))?,
            None => String::new(),
        };
        candidates.push(Candidate { mv, why });
    }
    Ok(Proposal {
        reasoning,
        checklist,
        candidates,
        stop: false,
    })
}

/// Parses the checklist answer of the first call: `{"checklist": ["…", …]}` (strings or
/// `{"done", "item"}` objects). An empty checklist is refused.
pub fn parse_checklist_answer(text: &str) -> Result<Vec<ChecklistItem>, AnswerError> {
    let obj = extract_object(text)?;
    let v = field(&obj, "", "checklist")?;
    let items = checklist(v, "checklist")?;
    if items.is_empty() {
        return Err(AnswerError::WrongType {
            field: "checklist".to_owned(),
            expected: "a non-empty array",
            found: "[]".to_owned(),
        });
    }
    Ok(items)
}

/// The JSON Schema of a step answer (for `response_format` where the provider supports it).
pub fn step_answer_schema() -> Value {
    let item = json!({
        "type": "object",
        "additionalProperties": false,
        "required": ["done", "item"],
        "properties": {
            "done": {"type": "boolean"},
            "item": {"type": "string"}
        }
    });
    json!({
        "type": "object",
        "additionalProperties": false,
        "required": ["reasoning", "checklist", "action"],
        "properties": {
            "reasoning": {"type": "string"},
            "checklist": {"type": "array", "items": item},
            "action": {
                "anyOf": [
                    {
                        "type": "object",
                        "additionalProperties": false,
                        "required": ["kind"],
                        "properties": {"kind": {"type": "string", "enum": ["stop"]}}
                    },
                    {
                        "type": "object",
                        "additionalProperties": false,
                        "required": ["kind", "view", "u", "v"],
                        "properties": {
                            "kind": {"type": "string", "enum": ["move"]},
                            "view": {"anyOf": [
                                {"type": "string", "enum": ["bev"]},
                                {"type": "integer", "enum": [0, 1, 2, 3]}
                            ]},
                            "u": {"type": "number", "minimum": 0, "maximum": 1000},
                            "v": {"type": "number", "minimum": 0, "maximum": 1000}
                        }
                    }
                ]
            }
        }
    })
}

/// The JSON Schema of a proposal with up to `max` candidates (or a stop).
pub fn proposal_schema(max: usize) -> Value {
    let mut s = step_answer_schema();
    let candidate = json!({
        "type": "object",
        "additionalProperties": false,
        "required": ["view", "u", "v", "why"],
        "properties": {
            "view": {"anyOf": [
                {"type": "string", "enum": ["bev"]},
                {"type": "integer", "enum": [0, 1, 2, 3]}
            ]},
            "u": {"type": "number", "minimum": 0, "maximum": 1000},
            "v": {"type": "number", "minimum": 0, "maximum": 1000},
            "why": {"type": "string"}
        }
    });
    let stop_only = s["properties"]["action"]["anyOf"][0].clone();
    s["properties"]["action"] = stop_only;
    s["properties"]["candidates"] =
        json!({"type": "array", "items": candidate, "minItems": 1, "maxItems": max});
    s["required"] = json!(["reasoning", "checklist"]);
    s
}

/// The JSON Schema of the checklist answer.
pub fn checklist_answer_schema() -> Value {
    json!({
        "type": "object",
        "additionalProperties": false,
        "required": ["checklist"],
        "properties": {
            "checklist": {"type": "array", "items": {"type": "string"}, "minItems": 1}
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"{"reasoning": "The door is ahead.",
        "checklist": [{"done": true, "item": "Leave the bedroom"}, {"done": false, "item": "Go to the door"}],
        "action": {"kind": "move", "view": "bev", "u": 512, "v": 300.5}}"#;

    fn err(text: &str) -> AnswerError {
        parse_step_answer(text).unwrap_err()
    }

    #[test]
    fn strict_json_parses() {
        let a = parse_step_answer(GOOD).unwrap();
        assert_eq!(a.reasoning, "The door is ahead.");
        assert_eq!(a.checklist.len(), 2);
        assert!(a.checklist[0].done && !a.checklist[1].done);
        assert_eq!(
            a.action,
            Action::Move(Move {
                view: ViewRef::Bev,
                u: 512.0,
                v: 300.5
            })
        );
        let stop =
            parse_step_answer(r#"{"reasoning":"here","checklist":[],"action":{"kind":"stop"}}"#)
                .unwrap();
        assert_eq!(stop.action, Action::Stop);
    }

    #[test]
    fn json_in_prose_or_a_code_fence_is_found() {
        let text =
            format!("Sure! Here is my answer:\n```json\n{GOOD}\n```\nGood luck {{not json}}");
        assert_eq!(
            parse_step_answer(&text).unwrap(),
            parse_step_answer(GOOD).unwrap()
        );
        // Braces inside strings do not confuse the scan.
        let tricky = r#"ok {"reasoning": "a } and a { in text", "checklist": ["[x] a", "b"],
            "action": {"kind": "move", "view": 2, "u": 0, "v": 1000}} trailing"#;
        let a = parse_step_answer(tricky).unwrap();
        assert_eq!(
            a.checklist[0],
            ChecklistItem {
                done: true,
                text: "a".into()
            }
        );
        assert_eq!(
            a.checklist[1],
            ChecklistItem {
                done: false,
                text: "b".into()
            }
        );
        assert!(matches!(
            a.action,
            Action::Move(Move {
                view: ViewRef::Ego(2),
                ..
            })
        ));
    }

    #[test]
    fn not_json_at_all() {
        let e = err("I think we should go left.");
        assert!(matches!(e, AnswerError::NotJson { .. }), "{e}");
        assert!(e.to_string().contains("no JSON object"), "{e}");
        assert_eq!(err("   \n"), AnswerError::Empty);
    }

    #[test]
    fn truncated_reply() {
        let cut = &GOOD[..GOOD.len() - 20];
        let e = err(cut);
        assert_eq!(e, AnswerError::Truncated { start: 0 });
        assert!(e.to_string().contains("truncated"), "{e}");
        let e = err(&format!("Answer: {cut}"));
        assert_eq!(e, AnswerError::Truncated { start: 8 });
    }

    #[test]
    fn invalid_json_names_the_position() {
        let e = err(r#"{"reasoning": "x", "checklist": [], "action": {"kind": "move",, }}"#);
        assert!(matches!(e, AnswerError::InvalidJson { line: 1, .. }), "{e}");
        assert!(e.to_string().contains("column"), "{e}");
        let e = err("[1, 2]");
        assert_eq!(e, AnswerError::NotAnObject { found: "an array" });
    }

    #[test]
    fn missing_fields_are_named_with_their_path() {
        let e = err(r#"{"checklist": [], "action": {"kind": "stop"}}"#);
        assert_eq!(e.to_string(), "field `reasoning` is missing");
        let e = err(
            r#"{"reasoning": "", "checklist": [], "action": {"kind": "move", "view": 1, "v": 3}}"#,
        );
        assert_eq!(e.to_string(), "field `action.u` is missing");
        let e =
            err(r#"{"reasoning": "", "checklist": [{"done": true}], "action": {"kind": "stop"}}"#);
        assert_eq!(e.to_string(), "field `checklist[0].item` is missing");
        let e = err(r#"{"reasoning": "", "checklist": [], "action": {"view": 1}}"#);
        assert_eq!(e.to_string(), "field `action.kind` is missing");
    }

    #[test]
    fn out_of_range_and_wrong_types() {
        let e = err(
            r#"{"reasoning": "", "checklist": [], "action": {"kind": "move", "view": 0, "u": 1200, "v": 3}}"#,
        );
        assert_eq!(
            e,
            AnswerError::OutOfRange {
                field: "action.u".into(),
                value: 1200.0
            }
        );
        assert_eq!(
            e.to_string(),
            "field `action.u` is 1200, it must be between 0 and 1000"
        );
        let e = err(
            r#"{"reasoning": "", "checklist": [], "action": {"kind": "move", "view": 0, "u": 5, "v": -1}}"#,
        );
        assert!(
            matches!(e, AnswerError::OutOfRange { ref field, .. } if field == "action.v"),
            "{e}"
        );
        let e = err(
            r#"{"reasoning": "", "checklist": [], "action": {"kind": "move", "view": 0, "u": "500", "v": 1}}"#,
        );
        assert!(
            matches!(e, AnswerError::WrongType { ref field, .. } if field == "action.u"),
            "{e}"
        );
        let e = err(r#"{"reasoning": 3, "checklist": [], "action": {"kind": "stop"}}"#);
        assert_eq!(e.to_string(), "field `reasoning` must be a string, got 3");
        let e = err(r#"{"reasoning": "", "checklist": {}, "action": {"kind": "stop"}}"#);
        assert!(
            matches!(e, AnswerError::WrongType { ref field, .. } if field == "checklist"),
            "{e}"
        );
        let e = err(r#"{"reasoning": "", "checklist": [], "action": "stop"}"#);
        assert!(
            matches!(e, AnswerError::WrongType { ref field, .. } if field == "action"),
            "{e}"
        );
    }

    #[test]
    fn bad_view_and_kind() {
        for bad in [r#""front""#, "4", "-1", "1.5", "null", r#""5""#] {
            let text = format!(
                r#"{{"reasoning": "", "checklist": [], "action": {{"kind": "move", "view": {bad}, "u": 1, "v": 1}}}}"#
            );
            let e = err(&text);
            assert!(matches!(e, AnswerError::BadView { .. }), "{bad}: {e}");
            assert!(
                e.to_string().contains("\"bev\" or one of the ego view ids"),
                "{e}"
            );
        }
        for (ok, want) in [
            (r#""BEV""#, ViewRef::Bev),
            (r#""3""#, ViewRef::Ego(3)),
            ("0", ViewRef::Ego(0)),
        ] {
            let text = format!(
                r#"{{"reasoning": "", "checklist": [], "action": {{"kind": "move", "view": {ok}, "u": 1, "v": 1}}}}"#
            );
            let a = parse_step_answer(&text).unwrap();
            assert!(
                matches!(a.action, Action::Move(m) if m.view == want),
                "{ok}"
            );
        }
        let e = err(r#"{"reasoning": "", "checklist": [], "action": {"kind": "fly"}}"#);
        assert_eq!(
            e.to_string(),
            "field `action.kind` is \"fly\"; it must be \"move\" or \"stop\""
        );
        assert!(
            e.feedback()
                .starts_with("Your previous reply could not be used: field `action.kind`")
        );
    }

    #[test]
    fn proposals_with_candidates_or_stop() {
        let text = r#"{"reasoning": "two doors", "checklist": ["[ ] Go to the door"],
            "candidates": [{"view": "bev", "u": 100, "v": 200, "why": "left door"},
                           {"view": 1, "u": 500, "v": 900}]}"#;
        let p = parse_proposal(text, 3).unwrap();
        assert!(!p.stop);
        assert_eq!(p.candidates.len(), 2);
        assert_eq!(p.candidates[0].why, "left door");
        assert_eq!(p.candidates[1].mv.view, ViewRef::Ego(1));
        assert_eq!(
            parse_proposal(text, 1).unwrap_err(),
            AnswerError::TooManyCandidates { count: 2, max: 1 }
        );
        let bad = text.replace("\"u\": 500", "\"u\": 5000");
        let e = parse_proposal(&bad, 3).unwrap_err();
        assert_eq!(
            e.to_string(),
            "field `candidates[1].u` is 5000, it must be between 0 and 1000"
        );
        let bad = text.replace("\"view\": 1", "\"view\": 7");
        let e = parse_proposal(&bad, 3).unwrap_err();
        assert!(
            e.to_string().starts_with("field `candidates[1].view` is 7"),
            "{e}"
        );
        let stop = r#"{"reasoning": "done", "checklist": [], "action": {"kind": "stop"}}"#;
        assert!(parse_proposal(stop, 3).unwrap().stop);
        let neither = r#"{"reasoning": "", "checklist": []}"#;
        assert_eq!(
            parse_proposal(neither, 3).unwrap_err().to_string(),
            "field `candidates` is missing"
        );
        let empty = r#"{"reasoning": "", "checklist": [], "candidates": []}"#;
        assert!(matches!(
            parse_proposal(empty, 3),
            Err(AnswerError::WrongType { .. })
        ));
    }

    #[test]
    fn checklist_answer() {
        let items =
            parse_checklist_answer(r#"{"checklist": ["Exit the room", "[x] Turn left"]}"#).unwrap();
        assert_eq!(items.len(), 2);
        assert!(!items[0].done && items[1].done);
        assert_eq!(items[1].to_string(), "[x] Turn left");
        assert!(parse_checklist_answer(r#"{"checklist": []}"#).is_err());
        assert!(parse_checklist_answer(r#"{"steps": []}"#).is_err());
    }

    #[test]
    fn schema_accepts_the_shape_the_parser_reads() {
        let s = step_answer_schema();
        assert_eq!(s["required"], json!(["reasoning", "checklist", "action"]));
        let any = s["properties"]["action"]["anyOf"].as_array().unwrap();
        assert_eq!(any.len(), 2);
        assert_eq!(checklist_answer_schema()["required"], json!(["checklist"]));
        let p = proposal_schema(3);
        assert_eq!(p["properties"]["candidates"]["maxItems"], json!(3));
        assert_eq!(
            p["properties"]["action"]["properties"]["kind"]["enum"],
            json!(["stop"])
        );
    }
}
