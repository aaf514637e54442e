//! What the model sees: the bird's-eye view of the map ([`bev`]) and colour renders of the map
//! from hypothetical poses ([`imagined`]); and for people, the episode's trajectory picture
//! ([`trajectory`]).

pub mod bev;
pub mod imagined;
pub mod skip;
pub mod trajectory;

pub use bev::{
    BevConfig, BevOverlay, BevRender, BevTransform, Pose2, render_bev, render_bev_including,
};
pub use imagined::{
    ImaginedConfig, ImaginedView, PinholeCamera, camera_looking_along, render_imagined,
};
