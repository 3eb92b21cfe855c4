//! Scene differences within one episode.
//!
//! Backward (default): `diff_t = so_t - so_{t-1}`, 0 at the episode's first frame. Forward:
//! `so_{t+1} - so_t`, 0 at its last frame. Angles are wrapped to (-pi, pi]; the scaled version
//! clips and divides the way calvin_env's `to_relative_action` does (0.02 m, 0.05 rad).

use std::f64::consts::PI;

use crate::schema::Kind;

/// Wrap an angle difference to (-pi, pi]. `rem_euclid` is numpy's `%` for a positive divisor,
/// so this equals `(d + pi) % (2 pi) - pi` bit for bit, with -pi mapped to pi.
pub fn wrap(d: f64) -> f64 {
    let w = (d + PI).rem_euclid(2.0 * PI) - PI;
    if w == -PI {
        PI
    } else {
        w
    }
}

/// Raw difference `b - a` of one field (angles wrapped).
pub fn raw(a: f64, b: f64, kind: Kind) -> f64 {
    match kind {
        Kind::Angle => wrap(b - a),
        _ => b - a,
    }
}

/// Scale a raw difference like CALVIN scales relative actions.
pub fn scale(d: f64, kind: Kind) -> f64 {
    match kind {
        Kind::Position => d.clamp(-0.02, 0.02) / 0.02,
        Kind::Angle => d.clamp(-0.05, 0.05) / 0.05,
        Kind::Binary => d,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_crossing_pi_wraps() {
        let d = raw(3.1, -3.1, Kind::Angle);
        assert!((d - (2.0 * PI - 6.2)).abs() < 1e-12, "{d}");
        assert_eq!(wrap(-PI), PI);
        assert_eq!(wrap(PI), PI);
        assert_eq!(scale(d, Kind::Angle), 1.0);
        assert_eq!(scale(-0.01, Kind::Position), -0.5);
        assert_eq!(scale(-1.0, Kind::Binary), -1.0);
    }
}
