//! The wire layer's public behaviour: version refusal, and decoding that never panics.

use gta_proto::wire::{
    self, Downlink, Hello, PROTOCOL_VERSION, Uplink, Vec3, VehicleKind, WireError, uplink,
};
use proptest::prelude::*;

fn hello(protocol_version: u32) -> Hello {
    Hello {
        robot_id: "rover-07".into(),
        vehicle_kind: VehicleKind::Rover.into(),
        protocol_version,
        ..Hello::default()
    }
}

#[test]
fn hello_with_another_version_is_refused_naming_both_versions() {
    let peer = PROTOCOL_VERSION + 41;
    let err = wire::check_hello(&hello(peer)).expect_err("another version is refused");
    let text = err.to_string();
    assert!(
        text.contains(&format!("version {peer}"))
            && text.contains(&format!("version {PROTOCOL_VERSION}")),
        "{text}"
    );

    let welcome = wire::welcome_for(&hello(peer));
    assert!(!welcome.accepted);
    assert!(welcome.refusal_text.contains(&peer.to_string()));
    assert_eq!(wire::check_hello(&hello(PROTOCOL_VERSION)), Ok(()));
}

#[test]
fn a_hello_round_trips_through_the_envelope() {
    let msg = Uplink {
        msg_seq: 1,
        stamp: Some(wire::Timestamp::from_ns(5)),
        body: Some(uplink::Body::Hello(hello(PROTOCOL_VERSION))),
    };
    let bytes = wire::encode(&msg).expect("encode");
    assert_eq!(wire::decode::<Uplink>(&bytes), Ok(msg));
}

#[test]
fn garbage_is_refused() {
    for bytes in [
        &[0xff_u8; 64][..],
        &[0x0a, 0x05, 0x01],
        &[0x52, 0xff, 0xff, 0xff, 0xff, 0x0f],
    ] {
        assert!(matches!(
            wire::decode::<Uplink>(bytes),
            Err(WireError::Malformed { .. })
        ));
        assert!(matches!(
            wire::decode::<Downlink>(bytes),
            Err(WireError::Malformed { .. })
        ));
    }
    assert!(matches!(
        wire::decode::<Uplink>(&[]),
        Err(WireError::MissingBody { .. })
    ));
}

proptest! {
    #[test]
    fn arbitrary_bytes_never_panic_when_decoded(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        // Either outcome is fine; what matters is that there is one.
        if let Ok(msg) = wire::decode::<Uplink>(&bytes) {
            prop_assert!(msg.body.is_some());
        }
        if let Ok(msg) = wire::decode::<Downlink>(&bytes) {
            prop_assert!(msg.body.is_some());
        }
    }

    #[test]
    fn arbitrary_points_are_accepted_only_when_finite(x in any::<f64>(), y in any::<f64>(), z in any::<f64>()) {
        let result = wire::point(Some(&Vec3 { x, y, z }), "go_to.target_m");
        prop_assert_eq!(result.is_ok(), x.is_finite() && y.is_finite() && z.is_finite());
    }
}
