//! Poses for the 3D views: CALVIN's euler angles (pybullet roll/pitch/yaw, extrinsic xyz,
//! `R = Rz(yaw) Ry(pitch) Rx(roll)`) as quaternions.

/// `[x, y, z, w]` of pybullet's `getQuaternionFromEuler([roll, pitch, yaw])`.
pub fn quat_from_euler(roll: f64, pitch: f64, yaw: f64) -> [f64; 4] {
    let (sr, cr) = (roll / 2.0).sin_cos();
    let (sp, cp) = (pitch / 2.0).sin_cos();
    let (sy, cy) = (yaw / 2.0).sin_cos();
    [
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rotate v by q (x, y, z, w).
    fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
        let [x, y, z, w] = q;
        let m = [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - z * w),
                2.0 * (x * z + y * w),
            ],
            [
                2.0 * (x * y + z * w),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - x * w),
            ],
            [
                2.0 * (x * z - y * w),
                2.0 * (y * z + x * w),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ];
        [0, 1, 2].map(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
    }

    #[test]
    fn extrinsic_xyz_is_rz_ry_rx() {
        // roll first about fixed X: the y axis goes to z; then yaw 90 deg about Z: x goes to y.
        let q = quat_from_euler(
            std::f64::consts::FRAC_PI_2,
            0.0,
            std::f64::consts::FRAC_PI_2,
        );
        let y = rotate(q, [0.0, 1.0, 0.0]);
        let x = rotate(q, [1.0, 0.0, 0.0]);
        assert!((y[2] - 1.0).abs() < 1e-12, "{y:?}");
        assert!((x[1] - 1.0).abs() < 1e-12, "{x:?}");
        let n: f64 = quat_from_euler(0.3, -0.2, 2.9).iter().map(|c| c * c).sum();
        assert!((n - 1.0).abs() < 1e-12);
    }
}
