//! Point labels, one byte per point, as the motion policy reads them (docs/fusion.md steps 3–6):
//! the names of the integers the fusion stages and `gondola_rt.labels.Label` share.
//!
//! Label images (one per view, from the planner's masks) use the same values for the pixels in a
//! mask and `LABEL_NO_MASK` (= obstacle) elsewhere; the robot label comes only from the
//! self-filter, never from an image.

/// Scene points in no mask: the table, clutter.
pub const LABEL_OBSTACLE: u8 = 0;
/// Points inside a gripper link (points on arm links are removed instead).
pub const LABEL_ROBOT: u8 = 1;
/// The object to grasp.
pub const LABEL_OBJECT: u8 = 2;
/// The target location.
pub const LABEL_LOCATION: u8 = 3;

/// A label-image pixel in no mask; its point is an obstacle.
pub const LABEL_NO_MASK: u8 = LABEL_OBSTACLE;

/// The values a label image may hold.
pub const IMAGE_LABELS: [u8; 3] = [LABEL_NO_MASK, LABEL_OBJECT, LABEL_LOCATION];

/// Every point label, by name, as the Python module exports them (`_core.LABELS`).
pub const LABELS: [(&str, u8); 4] = [
    ("OBSTACLE", LABEL_OBSTACLE),
    ("ROBOT", LABEL_ROBOT),
    ("OBJECT", LABEL_OBJECT),
    ("LOCATION", LABEL_LOCATION),
];
