//! Generated city layouts (docs/dense.md#generated-layouts): scenarios beyond the Frisco
//! variants, made from a few parameters, as the scenario text the rest of skysep reads.
//!
//! Files: `text` (the traffic every layout shares and the scenario text made of a
//! geometry), `crossing` (where two straight legs meet), one file per layout kind.
//!
//! The grid layout: `rows` east–west and `cols` north–south one-way corridors, `spacing_m`
//! apart, crossing at every intersection (each one a bottleneck). Neighbouring corridors fly
//! opposite ways, as one-way streets do. Each corridor starts and ends one spacing outside
//! the grid, so launches are clear of the first crossing. Corridors go to the companies in
//! turn (R1, C1, R2, C2, ...: company k gets every M-th), so no two companies launch on one
//! corridor; companies alternate the X and Y configurations. Everything else (timing,
//! separation, speeds, reward) is the Frisco scenario's. No randomness: the same parameters
//! give the same file.
//!
//! The radial layout: `hubs` distribution centres on a square grid `hub_spacing_m` apart,
//! each with `spokes` outbound one-way routes (deliveries) leaving from an exit ring around
//! it, `spoke_length_m` long. Spokes of one hub never cross; spokes of neighbouring hubs
//! cross where they are long enough to reach each other, and every such crossing becomes a
//! waypoint of both routes and a bottleneck. Alternate hubs turn their spokes by half a
//! spoke's angle, so row and column neighbours never point spokes along one line (where
//! farther hubs would, the layout is refused). A hub's spokes go to the companies in turn,
//! so every company flies from every hub.
//!
//! The random-routes layout: merge points scattered over a square city, and routes that
//! each fly through a few of them in one general direction, every meeting of two routes a
//! bottleneck (seeded; `random`).

mod crossing;
mod grid;
mod radial;
mod random;
mod text;

pub use grid::GridLayout;
pub use radial::RadialLayout;
pub use random::RandomLayout;
pub use text::{LayoutError, Traffic};
