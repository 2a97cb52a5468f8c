//! Where two straight legs of different routes meet, and how close launch points and
//! parallel legs may come.

/// Distance between neighbouring spokes' launch points on a hub's exit ring, metres: three
/// NMAC distances of Frisco's separation, so simultaneous launches are clear of each other.
pub(super) const EXIT_GAP_M: f64 = 300.0;

/// Sine of the smallest angle two crossing spokes may meet at: flatter than this, two
/// routes run along each other (a merge, not a crossing) and the layout is refused.
const MIN_CROSSING_SIN: f64 = 0.05;

/// Where segments a0→a1 and b0→b1 cross strictly inside both: (t along a, u along b, x, y);
/// `Ok(None)` if they do not, `Err(())` if they are (nearly) parallel and overlap.
#[allow(clippy::type_complexity)]
pub(super) fn crossing(
    a0: (f64, f64),
    a1: (f64, f64),
    b0: (f64, f64),
    b1: (f64, f64),
) -> Result<Option<(f64, f64, f64, f64)>, ()> {
    let (rx, ry) = (a1.0 - a0.0, a1.1 - a0.1);
    let (sx, sy) = (b1.0 - b0.0, b1.1 - b0.1);
    let den = rx * sy - ry * sx;
    let (qx, qy) = (b0.0 - a0.0, b0.1 - a0.1);
    let (lr, ls) = ((rx * rx + ry * ry).sqrt(), (sx * sx + sy * sy).sqrt());
    if den.abs() < MIN_CROSSING_SIN * lr * ls {
        // Nearly parallel: a problem only if they come within reach of each other.
        let off = (qx * ry - qy * rx).abs() / lr;
        let t0 = (qx * rx + qy * ry) / (lr * lr);
        let t1 = ((b1.0 - a0.0) * rx + (b1.1 - a0.1) * ry) / (lr * lr);
        let overlap = t0.max(t1) > 0.0 && t0.min(t1) < 1.0;
        return if off < EXIT_GAP_M && overlap {
            Err(())
        } else {
            Ok(None)
        };
    }
    let t = (qx * sy - qy * sx) / den;
    let u = (qx * ry - qy * rx) / den;
    // A crossing at a spoke's very end would be a waypoint on top of another.
    let inside = |v: f64| v > 1e-6 && v < 1.0 - 1e-6;
    Ok((inside(t) && inside(u)).then_some((t, u, a0.0 + t * rx, a0.1 + t * ry)))
}
