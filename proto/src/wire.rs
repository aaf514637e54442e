//! The wire protocol: the messages of `proto/gta.proto` (package `gta.v1`), the version check,
//! size-limited encode/decode of the two envelopes, and conversions to the types the rest of gta
//! uses (`nalgebra` poses, nanosecond timestamps).
//!
//! The generated messages live in [`pb`] and are re-exported here, so `wire::Uplink`,
//! `wire::uplink::Body` and so on. With the `grpc` feature, [`pb`] also holds the `Link` service:
//! `link_client::LinkClient` (the robot) and `link_server::{Link, LinkServer}` (the server).
//! Neither comes with a transport; the binaries bring tonic's.
//!
//! Frames and units follow DESIGN §4: world z-up, `world_from_camera` maps camera optical-frame
//! points (x right, y down, z forward) to the world, a [`Timestamp`] is nanoseconds on one
//! Clock. Wire changes are listed in `proto/CHANGES.md`.

use std::fmt;

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use prost::Message;

/// Code generated from `gta.proto` by prost (and tonic, with the `grpc` feature).
#[allow(
    clippy::all,
    clippy::pedantic,
    missing_docs,
    missing_debug_implementations,
    rustdoc::all
)]
pub mod pb {
    include!(concat!(env!("OUT_DIR"), "/gta.v1.rs"));
}

pub use pb::*;

/// The `google.protobuf.FileDescriptorSet` of `gta.proto` (serialised): the schema MCAP
/// recordings give gta's own messages (`protobuf` encoding, schema name `gta.v1.<Message>`).
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/gta_descriptor_set.bin"));

/// The protocol version this build speaks; both sides must speak the same one. Bump it for
/// every change that an older peer would misread, and record it in `proto/CHANGES.md`.
pub const PROTOCOL_VERSION: u32 = 1;

/// Largest encoded envelope, in bytes, that [`encode`] produces and [`decode`] accepts (32 MiB).
/// Servers and clients should set tonic's `max_decoding_message_size` /
/// `max_encoding_message_size` to the same value.
pub const MAX_MESSAGE_BYTES: usize = 32 << 20;

/// Quaternions with a norm below this are refused rather than normalised.
const MIN_QUAT_NORM: f64 = 1e-6;

/// Errors of the wire layer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    /// An envelope is larger than [`MAX_MESSAGE_BYTES`].
    #[error("{kind} message of {len} bytes exceeds the limit of {max} bytes")]
    TooLarge {
        /// `"Uplink"` or `"Downlink"`.
        kind: &'static str,
        /// Its size in bytes.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// Bytes that are not a valid envelope (truncated, corrupted, or not protobuf).
    #[error("malformed {kind} message ({len} bytes)")]
    Malformed {
        /// `"Uplink"` or `"Downlink"`.
        kind: &'static str,
        /// Size of the bytes, in bytes.
        len: usize,
        /// What prost found.
        #[source]
        source: prost::DecodeError,
    },
    /// An envelope without a body: empty, or a body kind this build does not know (sent by a
    /// newer peer). Receivers skip such a message rather than end the session.
    #[error("{kind} message {msg_seq} has no body (empty, or a kind this build does not know)")]
    MissingBody {
        /// `"Uplink"` or `"Downlink"`.
        kind: &'static str,
        /// The envelope's sequence number.
        msg_seq: u64,
    },
    /// The peer speaks another protocol version.
    #[error(
        "incompatible protocol version: the peer speaks version {peer}, this side speaks version {ours}"
    )]
    IncompatibleVersion {
        /// [`PROTOCOL_VERSION`].
        ours: u32,
        /// The peer's version (0: the peer sent none).
        peer: u32,
    },
    /// The server refused the session.
    #[error("the server refused the session ({reason:?}): {text}")]
    Refused {
        /// Why.
        reason: RefusalReason,
        /// The server's explanation.
        text: String,
    },
    /// A message field that must be present is absent.
    #[error("missing field `{field}`")]
    MissingField {
        /// Path of the field, for example `keyframe.world_from_camera`.
        field: String,
    },
    /// A number that must be finite is NaN or infinite.
    #[error("field `{field}` is not finite ({value})")]
    NonFinite {
        /// Path of the field, for example `state.world_from_body.translation_m.x`.
        field: String,
        /// Its value.
        value: f64,
    },
    /// A rotation quaternion with (nearly) zero norm, which describes no rotation.
    #[error("field `{field}` is not a rotation: its quaternion has norm {norm}")]
    ZeroNormQuaternion {
        /// Path of the field, for example `keyframe.world_from_camera.rotation`.
        field: String,
        /// Its norm.
        norm: f64,
    },
    /// A bytes field of fixed size has another size.
    #[error("field `{field}` must be {expected} bytes long, got {len}")]
    BadLength {
        /// Path of the field.
        field: &'static str,
        /// The size it must have.
        expected: usize,
        /// Its size.
        len: usize,
    },
}

/// One of the two envelopes, [`Uplink`] (robot to server) or [`Downlink`] (server to robot).
/// Sealed: implemented for these two only.
pub trait Envelope: Message + Default + sealed::Sealed {
    /// `"Uplink"` or `"Downlink"`, for error messages.
    const KIND: &'static str;
    /// The envelope's sequence number.
    fn msg_seq(&self) -> u64;
    /// Whether a body is set.
    fn has_body(&self) -> bool;
}

mod sealed {
    pub trait Sealed {}
    impl Sealed for super::Uplink {}
    impl Sealed for super::Downlink {}
}

impl Envelope for Uplink {
    const KIND: &'static str = "Uplink";
    fn msg_seq(&self) -> u64 {
        self.msg_seq
    }
    fn has_body(&self) -> bool {
        self.body.is_some()
    }
}

impl Envelope for Downlink {
    const KIND: &'static str = "Downlink";
    fn msg_seq(&self) -> u64 {
        self.msg_seq
    }
    fn has_body(&self) -> bool {
        self.body.is_some()
    }
}

/// Encodes an envelope. Refuses one without a body or larger than [`MAX_MESSAGE_BYTES`].
/// Encoding is deterministic: the same message always gives the same bytes.
pub fn encode<E: Envelope>(msg: &E) -> Result<Vec<u8>, WireError> {
    if !msg.has_body() {
        return Err(WireError::MissingBody {
            kind: E::KIND,
            msg_seq: msg.msg_seq(),
        });
    }
    let len = msg.encoded_len();
    if len > MAX_MESSAGE_BYTES {
        return Err(WireError::TooLarge {
            kind: E::KIND,
            len,
            max: MAX_MESSAGE_BYTES,
        });
    }
    Ok(msg.encode_to_vec())
}

/// Decodes an envelope (`decode::<Uplink>(bytes)`). Oversized, malformed or bodiless bytes give
/// an error; no input panics.
pub fn decode<E: Envelope>(bytes: &[u8]) -> Result<E, WireError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(WireError::TooLarge {
            kind: E::KIND,
            len: bytes.len(),
            max: MAX_MESSAGE_BYTES,
        });
    }
    let msg = E::decode(bytes).map_err(|source| WireError::Malformed {
        kind: E::KIND,
        len: bytes.len(),
        source,
    })?;
    if !msg.has_body() {
        return Err(WireError::MissingBody {
            kind: E::KIND,
            msg_seq: msg.msg_seq(),
        });
    }
    Ok(msg)
}

fn check_version(peer: u32) -> Result<(), WireError> {
    if peer == PROTOCOL_VERSION {
        Ok(())
    } else {
        Err(WireError::IncompatibleVersion {
            ours: PROTOCOL_VERSION,
            peer,
        })
    }
}

/// The server's version check of a robot's [`Hello`]: refuses a robot that speaks another
/// protocol version, with a message naming both. Authentication is not checked here.
pub fn check_hello(hello: &Hello) -> Result<(), WireError> {
    check_version(hello.protocol_version)
}

/// The server's [`Welcome`] for a [`Hello`], as far as the version check goes: accepted, or
/// refused with [`RefusalReason::ProtocolVersion`] and the text of [`check_hello`]'s error.
pub fn welcome_for(hello: &Hello) -> Welcome {
    match check_hello(hello) {
        Ok(()) => Welcome {
            protocol_version: PROTOCOL_VERSION,
            accepted: true,
            refusal: RefusalReason::Unspecified.into(),
            refusal_text: String::new(),
        },
        Err(err) => Welcome {
            protocol_version: PROTOCOL_VERSION,
            accepted: false,
            refusal: RefusalReason::ProtocolVersion.into(),
            refusal_text: err.to_string(),
        },
    }
}

/// The robot's check of the server's [`Welcome`]: the session was accepted and the server
/// speaks this protocol version.
pub fn check_welcome(welcome: &Welcome) -> Result<(), WireError> {
    if !welcome.accepted {
        return Err(WireError::Refused {
            reason: welcome.refusal(),
            text: welcome.refusal_text.clone(),
        });
    }
    check_version(welcome.protocol_version)
}

impl fmt::Debug for Hello {
    /// Like the derived `Debug`, with the auth token redacted.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let token = if self.auth_token.is_empty() {
            ""
        } else {
            "<redacted>"
        };
        f.debug_struct("Hello")
            .field("robot_id", &self.robot_id)
            .field(
                "vehicle_kind",
                &VehicleKind::try_from(self.vehicle_kind).map_err(|_| self.vehicle_kind),
            )
            .field("protocol_version", &self.protocol_version)
            .field("auth_token", &token)
            .field("intrinsics", &self.intrinsics)
            .field("map_params", &self.map_params)
            .finish()
    }
}

/// `opt`, or [`WireError::MissingField`] naming `field` when it is absent.
pub fn require<'a, T>(opt: Option<&'a T>, field: &str) -> Result<&'a T, WireError> {
    opt.ok_or_else(|| WireError::MissingField {
        field: field.to_owned(),
    })
}

fn finite(value: f64, field: &str, part: &str) -> Result<f64, WireError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(WireError::NonFinite {
            field: format!("{field}.{part}"),
            value,
        })
    }
}

/// The pose in an optional message field, validated: absent, non-finite or zero-norm rotation →
/// an error naming `field`.
pub fn isometry(pose: Option<&Pose>, field: &str) -> Result<Isometry3<f64>, WireError> {
    require(pose, field)?.to_isometry(field)
}

/// The point in an optional message field, validated: absent or non-finite → an error naming
/// `field`.
pub fn point(v: Option<&Vec3>, field: &str) -> Result<Point3<f64>, WireError> {
    require(v, field)?.to_vector(field).map(Point3::from)
}

impl Timestamp {
    /// A timestamp of `ns` nanoseconds.
    pub const fn from_ns(ns: i64) -> Self {
        Self { ns }
    }
}

impl From<i64> for Timestamp {
    fn from(ns: i64) -> Self {
        Self { ns }
    }
}

impl From<Timestamp> for i64 {
    fn from(t: Timestamp) -> Self {
        t.ns
    }
}

impl Vec3 {
    /// The vector, validated: a non-finite component → an error naming `field`.
    pub fn to_vector(&self, field: &str) -> Result<Vector3<f64>, WireError> {
        Ok(Vector3::new(
            finite(self.x, field, "x")?,
            finite(self.y, field, "y")?,
            finite(self.z, field, "z")?,
        ))
    }
}

impl From<Vector3<f64>> for Vec3 {
    fn from(v: Vector3<f64>) -> Self {
        Self {
            x: v.x,
            y: v.y,
            z: v.z,
        }
    }
}

impl From<Point3<f64>> for Vec3 {
    fn from(p: Point3<f64>) -> Self {
        p.coords.into()
    }
}

impl Quat {
    /// The rotation, validated and normalised: a non-finite component or a (nearly) zero norm →
    /// an error naming `field`.
    pub fn to_unit_quaternion(&self, field: &str) -> Result<UnitQuaternion<f64>, WireError> {
        let q = Quaternion::new(
            finite(self.w, field, "w")?,
            finite(self.x, field, "x")?,
            finite(self.y, field, "y")?,
            finite(self.z, field, "z")?,
        );
        let norm = q.norm();
        // A finite quaternion can still overflow to an infinite norm (components near f64::MAX).
        if !(norm.is_finite() && norm >= MIN_QUAT_NORM) {
            return Err(WireError::ZeroNormQuaternion {
                field: field.to_owned(),
                norm,
            });
        }
        Ok(UnitQuaternion::new_unchecked(q / norm))
    }
}

impl From<UnitQuaternion<f64>> for Quat {
    fn from(q: UnitQuaternion<f64>) -> Self {
        Self {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }
    }
}

impl Pose {
    /// The wire form of a transform.
    pub fn from_isometry(iso: &Isometry3<f64>) -> Self {
        Self {
            translation_m: Some(iso.translation.vector.into()),
            rotation: Some(iso.rotation.into()),
        }
    }

    /// The transform, validated: a missing or non-finite translation, or a missing, non-finite
    /// or zero-norm rotation → an error naming `field` (the path of this pose, for example
    /// `keyframe.world_from_camera`). The rotation is normalised.
    pub fn to_isometry(&self, field: &str) -> Result<Isometry3<f64>, WireError> {
        let t = require(
            self.translation_m.as_ref(),
            &format!("{field}.translation_m"),
        )?;
        let t = t.to_vector(&format!("{field}.translation_m"))?;
        let r = require(self.rotation.as_ref(), &format!("{field}.rotation"))?;
        let r = r.to_unit_quaternion(&format!("{field}.rotation"))?;
        Ok(Isometry3::from_parts(Translation3::from(t), r))
    }
}

impl From<&Isometry3<f64>> for Pose {
    fn from(iso: &Isometry3<f64>) -> Self {
        Self::from_isometry(iso)
    }
}

impl From<Isometry3<f64>> for Pose {
    fn from(iso: Isometry3<f64>) -> Self {
        Self::from_isometry(&iso)
    }
}

/// Size of [`MapDelta::content_hash`], bytes.
pub const CONTENT_HASH_BYTES: usize = 16;

impl MapDelta {
    /// The content hash as a fixed-size array; an error when it is not
    /// [`CONTENT_HASH_BYTES`] long.
    pub fn content_hash_array(&self) -> Result<[u8; CONTENT_HASH_BYTES], WireError> {
        <[u8; CONTENT_HASH_BYTES]>::try_from(self.content_hash.as_slice()).map_err(|_| {
            WireError::BadLength {
                field: "map_delta.content_hash",
                expected: CONTENT_HASH_BYTES,
                len: self.content_hash.len(),
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hello(version: u32) -> Hello {
        Hello {
            robot_id: "r1".into(),
            vehicle_kind: VehicleKind::Drone.into(),
            protocol_version: version,
            auth_token: "s3cret-token".into(),
            intrinsics: None,
            map_params: None,
        }
    }

    #[test]
    fn hello_debug_redacts_the_token() {
        let text = format!("{:?}", hello(1));
        assert!(!text.contains("s3cret"), "{text}");
        assert!(
            text.contains("<redacted>") && text.contains("Drone"),
            "{text}"
        );
    }

    #[test]
    fn check_hello_accepts_same_version_and_refuses_another() {
        assert_eq!(check_hello(&hello(PROTOCOL_VERSION)), Ok(()));
        let err = check_hello(&hello(7)).unwrap_err();
        assert_eq!(
            err,
            WireError::IncompatibleVersion {
                ours: PROTOCOL_VERSION,
                peer: 7
            }
        );
        let text = err.to_string();
        assert!(text.contains('7') && text.contains(&PROTOCOL_VERSION.to_string()));
    }

    #[test]
    fn welcome_for_and_check_welcome_agree() {
        let ok = welcome_for(&hello(PROTOCOL_VERSION));
        assert!(ok.accepted);
        assert_eq!(check_welcome(&ok), Ok(()));

        let refused = welcome_for(&hello(0));
        assert!(!refused.accepted);
        assert_eq!(refused.refusal(), RefusalReason::ProtocolVersion);
        let err = check_welcome(&refused).unwrap_err();
        assert!(
            matches!(err, WireError::Refused { reason: RefusalReason::ProtocolVersion, ref text } if text.contains("version 0"))
        );

        let newer_server = Welcome {
            protocol_version: PROTOCOL_VERSION + 1,
            accepted: true,
            ..Welcome::default()
        };
        assert!(matches!(
            check_welcome(&newer_server),
            Err(WireError::IncompatibleVersion { .. })
        ));
    }

    #[test]
    fn pose_round_trips_through_isometry() {
        let iso = Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.1, 0.2, -0.3));
        let back = Pose::from(&iso).to_isometry("pose").unwrap();
        assert!((back.translation.vector - iso.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&iso.rotation) < 1e-12);
    }

    #[test]
    fn pose_rotation_is_normalised() {
        let pose = Pose {
            translation_m: Some(Vec3::default()),
            rotation: Some(Quat {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 2.0,
            }),
        };
        let iso = pose.to_isometry("p").unwrap();
        assert!((iso.rotation.into_inner().norm() - 1.0).abs() < 1e-15);
        assert!(iso.rotation.angle() < 1e-15);
    }

    #[test]
    fn invalid_poses_are_refused_naming_the_field() {
        let good = Pose::from(Isometry3::identity());

        let mut nan = good;
        nan.translation_m = Some(Vec3 {
            x: 0.0,
            y: f64::NAN,
            z: 0.0,
        });
        let err = nan.to_isometry("keyframe.world_from_camera").unwrap_err();
        assert!(
            err.to_string()
                .contains("keyframe.world_from_camera.translation_m.y"),
            "{err}"
        );

        let mut zero = good;
        zero.rotation = Some(Quat::default());
        let err = zero.to_isometry("state.world_from_body").unwrap_err();
        assert!(
            matches!(err, WireError::ZeroNormQuaternion { ref field, .. } if field == "state.world_from_body.rotation"),
            "{err}"
        );

        let mut huge = good;
        huge.rotation = Some(Quat {
            x: f64::MAX,
            y: f64::MAX,
            z: 0.0,
            w: 0.0,
        });
        assert!(matches!(
            huge.to_isometry("p"),
            Err(WireError::ZeroNormQuaternion { .. })
        ));

        let mut inf = good;
        inf.rotation = Some(Quat {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: f64::INFINITY,
        });
        assert!(matches!(
            inf.to_isometry("p"),
            Err(WireError::NonFinite { ref field, .. }) if field == "p.rotation.w"
        ));

        let missing = Pose {
            translation_m: None,
            ..good
        };
        assert_eq!(
            missing.to_isometry("p"),
            Err(WireError::MissingField {
                field: "p.translation_m".into()
            })
        );
        assert_eq!(
            isometry(None, "go_to.pose"),
            Err(WireError::MissingField {
                field: "go_to.pose".into()
            })
        );
    }

    #[test]
    fn point_validates() {
        let p = point(
            Some(&Vec3 {
                x: 1.0,
                y: 2.0,
                z: 3.0,
            }),
            "go_to.target_m",
        )
        .unwrap();
        assert_eq!(p, Point3::new(1.0, 2.0, 3.0));
        let err = point(
            Some(&Vec3 {
                x: f64::NEG_INFINITY,
                y: 0.0,
                z: 0.0,
            }),
            "go_to.target_m",
        )
        .unwrap_err();
        assert!(err.to_string().contains("go_to.target_m.x"), "{err}");
    }

    #[test]
    fn timestamp_converts_to_and_from_ns() {
        let t = Timestamp::from(-5_i64);
        assert_eq!(i64::from(t), -5);
        assert_eq!(Timestamp::from_ns(i64::MAX).ns, i64::MAX);
    }

    #[test]
    fn encode_and_decode_refuse_bodiless_and_oversized_envelopes() {
        let empty = Uplink {
            msg_seq: 3,
            ..Uplink::default()
        };
        assert_eq!(
            encode(&empty),
            Err(WireError::MissingBody {
                kind: "Uplink",
                msg_seq: 3
            })
        );
        assert_eq!(
            decode::<Uplink>(&empty.encode_to_vec()),
            Err(WireError::MissingBody {
                kind: "Uplink",
                msg_seq: 3
            })
        );

        let big = Uplink {
            msg_seq: 1,
            stamp: None,
            body: Some(uplink::Body::Keyframe(Keyframe {
                color_jpeg: vec![0; MAX_MESSAGE_BYTES],
                ..Keyframe::default()
            })),
        };
        assert!(matches!(
            encode(&big),
            Err(WireError::TooLarge { kind: "Uplink", .. })
        ));
        let bytes = big.encode_to_vec();
        assert!(matches!(
            decode::<Uplink>(&bytes),
            Err(WireError::TooLarge { kind: "Uplink", len, .. }) if len == bytes.len()
        ));
    }

    #[test]
    fn content_hash_must_have_sixteen_bytes() {
        let mut delta = MapDelta {
            content_hash: (0..16).collect(),
            ..MapDelta::default()
        };
        assert_eq!(delta.content_hash_array().unwrap()[15], 15);
        delta.content_hash.pop();
        assert_eq!(
            delta.content_hash_array(),
            Err(WireError::BadLength {
                field: "map_delta.content_hash",
                expected: 16,
                len: 15
            })
        );
    }
}
