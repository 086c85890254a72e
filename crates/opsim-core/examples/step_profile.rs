//! Steps a lattice of oriented particles with 27-member groups; for profiling the hot loop.
//! `cargo run --release --example step_profile -- 20 200`
use opsim_core::settings::Params;
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec};
use opsim_core::world::World;
use opsim_core::Vec3;

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().unwrap())
        .collect();
    let (n, steps) = (
        args.first().copied().unwrap_or(20),
        args.get(1).copied().unwrap_or(100),
    );
    let h = 0.05;
    let mut pos = Vec::new();
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                pos.push(Vec3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5) * h);
            }
        }
    }
    let np = pos.len();
    let edges = opsim_core::neighbors::radius_edges(&pos, 1.75 * h).unwrap();
    let spec = BodySpec {
        masses: vec![0.125; np],
        pinned: (0..np).map(|i| i < n * n).collect(),
        orientations: None,
        radii: vec![Vec3::repeat(0.5 * h); np],
        oriented: true,
        groups: GroupSpec::Implicit(edges),
        mode: Mode::Rigid,
        beta: 0.0,
        alpha: vec![1.0; np],
        plasticity: None,
        stiffness: None,
        positions: pos,
    };
    let mut w = World::new(Params::default()).unwrap();
    w.set_threads(1).unwrap();
    w.add_body(&spec).unwrap();
    let t = std::time::Instant::now();
    w.step(steps).unwrap();
    let ms = t.elapsed().as_secs_f64() * 1e3 / steps as f64;
    println!(
        "{n}^3: {ms:.3} ms/step, {} memberships",
        w.groups().members.len()
    );
}
