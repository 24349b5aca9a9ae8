//! The looks of the walkers: the target's second shirt colour, and the distractors' looks (the
//! target's with its hue turned) with the calibration tables that turn a similarity level into
//! a hue shift (docs/scenarios.md).

use crate::agents::Walker;
use crate::scenario::ShirtPattern;

/// The second colour of a shirt's pattern (stripes, checks): 255 - c / 2 per channel.
pub(crate) fn shirt_alt(c: [u8; 3]) -> [u8; 3] {
    [255 - c[0] / 2, 255 - c[1] / 2, 255 - c[2] / 2]
}

/// `c` with its hue turned by `degrees` (HSV: saturation and value kept).
pub fn hue_rotated(c: [u8; 3], degrees: f32) -> [u8; 3] {
    let [r, g, b] = c.map(|x| x as f32 / 255.0);
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let delta = max - min;
    if delta <= 0.0 {
        return c;
    }
    let hue = if max == r {
        60.0 * ((g - b) / delta).rem_euclid(6.0)
    } else if max == g {
        60.0 * ((b - r) / delta + 2.0)
    } else {
        60.0 * ((r - g) / delta + 4.0)
    };
    let h = (hue + degrees).rem_euclid(360.0) / 60.0;
    let x = delta * (1.0 - (h.rem_euclid(2.0) - 1.0).abs());
    let (r1, g1, b1) = match h as u32 {
        0 => (delta, x, 0.0),
        1 => (x, delta, 0.0),
        2 => (0.0, delta, x),
        3 => (0.0, x, delta),
        4 => (x, 0.0, delta),
        _ => (delta, 0.0, x),
    };
    [r1, g1, b1].map(|v| ((v + min) * 255.0).round().clamp(0.0, 255.0) as u8)
}

/// A look-alike's look: the target's, its shirt and stripe colours turned by `hue_shift`
/// degrees (the feature sees hue: docs/perception.md, "Similarity levels").
pub fn hue_shifted_look(target: &Walker, hue_shift: f32) -> ([u8; 3], [u8; 3], ShirtPattern) {
    (
        hue_rotated(target.shirt, hue_shift),
        hue_rotated(target.alt, hue_shift),
        target.pattern,
    )
}

/// The hue shift (degrees, of the sign of `direction`: up or down the hue circle) that gives
/// a look-alike the perception similarity `level` (the paper's 55-75 / 75-90 / >90 % bands):
/// the inverse of the measured, decreasing curve of that direction (`CALIBRATION_UP`,
/// `CALIBRATION_DOWN`; docs/scenarios.md). Levels below a curve's last point get its shift.
pub fn hue_shift_for(level: f32, direction: f32) -> f32 {
    let c: &[(f32, f32)] = if direction < 0.0 {
        &CALIBRATION_DOWN
    } else {
        &CALIBRATION_UP
    };
    let magnitude = inverse_of_decreasing(c, level);
    if direction < 0.0 {
        -magnitude
    } else {
        magnitude
    }
}

/// The x at which the decreasing curve `c` of (x, y) points, linearly interpolated, takes
/// the value `y`: its first x above its first y, its last x below its last y; on a plateau
/// of equal y, the plateau's first x.
fn inverse_of_decreasing(c: &[(f32, f32)], y: f32) -> f32 {
    let (Some(&(x_first, y_first)), Some(&(x_last, _))) = (c.first(), c.last()) else {
        return 0.0;
    };
    if y >= y_first {
        return x_first;
    }
    for w in c.windows(2) {
        let ((x0, y0), (x1, y1)) = (w[0], w[1]);
        if y >= y1 && y0 > y1 {
            return x0 + (x1 - x0) * (y0 - y) / (y0 - y1);
        }
    }
    x_last
}

/// (hue shift of the shirt in degrees, median SFC score of that look relative to the target's
/// under the same view), turning the hue up; measured with `cel-calibrate-distractors
/// --pixel-step 2 --set background_exponent=0.5 --direction 1` (the pipelines' perception) on
/// training-4: 4 seeds, 120 frames per shift. Decreasing; it flattens out after 47.5 degrees.
/// Re-measure when the perception stage's feature changes.
pub const CALIBRATION_UP: [(f32, f32); 20] = [
    (0.0, 1.000),
    (2.5, 0.990),
    (5.0, 0.983),
    (7.5, 0.967),
    (10.0, 0.929),
    (12.5, 0.903),
    (15.0, 0.819),
    (17.5, 0.797),
    (20.0, 0.789),
    (22.5, 0.777),
    (25.0, 0.762),
    (27.5, 0.753),
    (30.0, 0.735),
    (32.5, 0.709),
    (35.0, 0.690),
    (37.5, 0.650),
    (40.0, 0.613),
    (42.5, 0.538),
    (45.0, 0.528),
    (47.5, 0.518),
];

/// As `CALIBRATION_UP`, turning the hue down (`--direction -1`).
pub const CALIBRATION_DOWN: [(f32, f32); 20] = [
    (0.0, 1.000),
    (2.5, 0.990),
    (5.0, 0.983),
    (7.5, 0.967),
    (10.0, 0.929),
    (12.5, 0.903),
    (15.0, 0.816),
    (17.5, 0.765),
    (20.0, 0.744),
    (22.5, 0.718),
    (25.0, 0.695),
    (27.5, 0.687),
    (30.0, 0.658),
    (32.5, 0.622),
    (35.0, 0.598),
    (37.5, 0.568),
    (40.0, 0.522),
    (42.5, 0.480),
    (45.0, 0.480),
    (47.5, 0.474),
];
