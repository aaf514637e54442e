//! Waiting on a robot's mirror on the test's own server (the robot-runtime tests run
//! `gta-onboard` against an in-process `gta-offboard` link server).

use std::time::Duration;

use gta_offboard::link::{Hub, Mirror};
use gta_proto::wire::CommandAck;

/// How often [`wait_for`] looks.
const POLL: Duration = Duration::from_millis(50);

/// Polls robot `robot`'s mirror until `f` gives a value, for at most `limit`; then panics
/// naming `what`, the hub's robots and the robot's last state and alerts.
pub async fn wait_for<T>(
    hub: &Hub,
    robot: &str,
    what: &str,
    limit: Duration,
    mut f: impl FnMut(&Mirror) -> Option<T>,
) -> T {
    let mut waited = Duration::ZERO;
    loop {
        if let Some(Some(x)) = hub.with_mirror(robot, &mut f) {
            return x;
        }
        assert!(
            waited < limit,
            "{what}: not within {} s (robots: {:?}; the robot's state and last alerts: {})",
            limit.as_secs(),
            hub.robots(),
            hub.with_mirror(robot, |m| {
                let n = m.alerts().len();
                let alerts: Vec<_> = m
                    .alerts()
                    .skip(n.saturating_sub(5))
                    .map(|a| a.text.clone())
                    .collect();
                format!("{:?}; {alerts:?}", m.state())
            })
            .unwrap_or_default()
        );
        tokio::time::sleep(POLL).await;
        waited += POLL;
    }
}

/// The robot's acknowledgement of command `id`, once it came.
pub fn ack_of(m: &Mirror, id: u64) -> Option<CommandAck> {
    m.acks().find(|a| a.command_id == id).cloned()
}

/// The robot's position as its last state gives it (world metres).
pub fn position(m: &Mirror) -> Option<[f64; 3]> {
    let t = m.state()?.world_from_body.as_ref()?.translation_m?;
    Some([t.x, t.y, t.z])
}
