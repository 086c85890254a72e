//! Dumps positions after a number of steps for a few lattice configurations (equivalence
//! checks of the fast lattice path): `cargo run --release --example lattice_equiv -- OUT STEPS`.
use opsim_core::settings::Params;
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec};
use opsim_core::world::World;
use opsim_core::{Quat, Vec3};
use std::io::Write;

fn lattice(d: [usize; 3], h: f64, shift: Vec3) -> Vec<Vec3> {
    let mut pos = Vec::new();
    for i in 0..d[0] {
        for j in 0..d[1] {
            for k in 0..d[2] {
                pos.push(Vec3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5) * h + shift);
            }
        }
    }
    pos
}

fn spec(pos: Vec<Vec3>, h: f64, radius: f64, mode: Mode, oriented: bool, pin: f64) -> BodySpec {
    let np = pos.len();
    let edges = opsim_core::neighbors::radius_edges(&pos, radius).unwrap();
    let orientations = Some(
        (0..np)
            .map(|i| Quat::from_euler_angles(0.1 * i as f64, 0.2, 0.05 * (i % 7) as f64))
            .collect(),
    );
    BodySpec {
        masses: (0..np).map(|i| 0.1 + 0.01 * (i % 5) as f64).collect(),
        pinned: pos.iter().map(|p| p.x < pin).collect(),
        orientations,
        radii: (0..np)
            .map(|i| Vec3::new(0.5, 0.4, 0.3 + 0.01 * (i % 3) as f64) * h)
            .collect(),
        oriented,
        groups: GroupSpec::Implicit(edges),
        mode,
        beta: 0.4,
        alpha: (0..np).map(|i| 0.7 + 0.03 * (i % 10) as f64).collect(),
        plasticity: None,
        stiffness: None,
        positions: pos,
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = &args[0];
    let steps: usize = args[1].parse().unwrap();
    let h = 0.05;
    let mut f = std::fs::File::create(out).unwrap();
    let cases: Vec<(&str, Vec<BodySpec>, bool)> = vec![
        (
            "bench10",
            vec![spec(
                lattice([10; 3], h, Vec3::zeros()),
                h,
                1.75 * h,
                Mode::Rigid,
                true,
                h,
            )],
            false,
        ),
        (
            "box754-linear",
            vec![spec(
                lattice([7, 5, 4], h, Vec3::new(1.0, -2.0, 3.0)),
                h,
                1.8 * h,
                Mode::Linear,
                true,
                0.0,
            )],
            true,
        ),
        (
            "two-bodies",
            vec![
                spec(
                    lattice([6, 1, 3], h, Vec3::zeros()),
                    h,
                    1.75 * h,
                    Mode::Rigid,
                    false,
                    h,
                ),
                spec(
                    lattice([5, 5, 5], h, Vec3::new(0.0, 0.0, 0.5)),
                    h,
                    1.2 * h,
                    Mode::Rigid,
                    true,
                    0.0,
                ),
                spec(
                    lattice([4, 6, 5], h, Vec3::new(0.0, 0.7, 0.5)),
                    h,
                    1.9 * h,
                    Mode::Linear,
                    true,
                    h,
                ),
            ],
            true,
        ),
    ];
    for (name, specs, plane) in cases {
        let mut w = World::new(Params::default()).unwrap();
        if plane {
            w.add_plane(Vec3::new(0.0, 0.0, 1.0), 0.02, 0.3).unwrap();
        }
        let mut scale: f64 = 0.0;
        for s in &specs {
            w.add_body(s).unwrap();
            for p in &s.positions {
                scale = scale.max((p - s.positions[0]).norm());
            }
        }
        w.step(steps).unwrap();
        for x in &w.particles().x {
            for v in x.iter() {
                f.write_all(&v.to_le_bytes()).unwrap();
            }
        }
        eprintln!("{name}: {} particles, scale {scale}", w.len());
    }
}
