//! Frequency and amplitude decay of a cantilever's first mode for the physical integrator's
//! time schemes and round counts, against the same model at a small time step.
//! `cargo run --release --example scheme_response`
use opsim_core::settings::{Acceleration, GlobalStep, Integrator, Params, PhysicalParams, Scheme};
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec};
use opsim_core::world::World;
use opsim_core::Vec3;

fn bar(k: f64) -> BodySpec {
    let (h, dims) = (0.01, [16usize, 3, 3]);
    let mut pos = Vec::new();
    for i in 0..dims[0] {
        for j in 0..dims[1] {
            for l in 0..dims[2] {
                pos.push(Vec3::new(i as f64, j as f64, l as f64) * h);
            }
        }
    }
    let n = pos.len();
    let edges = opsim_core::neighbors::radius_edges(&pos, 1.75 * h).unwrap();
    BodySpec {
        masses: vec![1000.0 * h * h * h; n],
        pinned: pos.iter().map(|p| p.x < 0.5 * h).collect(),
        orientations: None,
        radii: vec![Vec3::repeat(0.5 * h); n],
        alpha: vec![1.0; n],
        oriented: false,
        groups: GroupSpec::Implicit(edges),
        mode: Mode::Rigid,
        beta: 0.0,
        plasticity: None,
        stiffness: Some(vec![k]),
        positions: pos,
    }
}

/// (frequency Hz, amplitude ratio per cycle, mean tip deflection over 2–4 s / static) of the
/// tip's vertical motion after gravity is switched on at rest.
fn response(
    scheme: Scheme,
    dt: f64,
    rounds: usize,
    accel: Acceleration,
    global: GlobalStep,
    k: f64,
) -> (f64, f64, f64) {
    let mut w = World::new(Params {
        dt,
        iterations: rounds,
        integrator: Integrator::Physical,
        physical: PhysicalParams {
            scheme,
            acceleration: accel,
            global,
            ..PhysicalParams::default()
        },
        ..Params::default()
    })
    .unwrap();
    w.set_threads(1).unwrap();
    let r = w.add_body(&bar(k)).unwrap();
    let tip: Vec<usize> = r
        .particles()
        .filter(|&i| w.particles().x_rest[i].x > 0.145)
        .collect();
    let z0 = tip.iter().map(|&i| w.particles().x_rest[i].z).sum::<f64>() / tip.len() as f64;
    let mut ws = w.clone();
    ws.solve_static(&opsim_core::settings::StaticOptions::default())
        .unwrap();
    let z_static = tip.iter().map(|&i| ws.particles().x[i].z).sum::<f64>() / tip.len() as f64 - z0;
    let t_end = 4.0;
    let steps = (t_end / dt).round() as usize;
    let mut zs = Vec::with_capacity(steps);
    for _ in 0..steps {
        w.step(1).unwrap();
        zs.push(tip.iter().map(|&i| w.particles().x[i].z).sum::<f64>() / tip.len() as f64 - z0);
    }
    // Oscillation about the static deflection; the mean of the last half shows whether the
    // dynamic run settles there.
    let settled = zs[steps / 2..].iter().sum::<f64>() / (steps - steps / 2) as f64;
    let mean = z_static;
    let d: Vec<f64> = zs.iter().map(|z| z - mean).collect();
    let mut ups = Vec::new();
    for i in 1..d.len() {
        if d[i - 1] < 0.0 && d[i] >= 0.0 {
            ups.push((i - 1) as f64 + d[i - 1] / (d[i - 1] - d[i]));
        }
    }
    let freq = if ups.len() >= 3 {
        (ups.len() - 1) as f64 / ((ups[ups.len() - 1] - ups[0]) * dt)
    } else {
        f64::NAN
    };
    // Peak amplitudes of the first two cycles.
    let mut peaks = Vec::new();
    for c in 0..ups.len().saturating_sub(1) {
        let (a, b) = (ups[c] as usize, ups[c + 1] as usize + 1);
        peaks.push(
            d[a..b.min(d.len())]
                .iter()
                .fold(0.0f64, |m, v| m.max(v.abs())),
        );
    }
    // Geometric mean of the cycle-to-cycle ratio, from the second cycle on (the first carries
    // the release transient of the higher modes).
    let ratio = if peaks.len() >= 3 {
        (peaks[peaks.len() - 1] / peaks[1]).powf(1.0 / (peaks.len() - 2) as f64)
    } else {
        f64::NAN
    };
    (freq, ratio, settled / mean)
}

fn main() {
    let k = 3e5;
    let (f_ref, r_ref, sag_ref) = response(
        Scheme::Midpoint,
        1.0 / 1200.0,
        100,
        Acceleration::None,
        GlobalStep::Direct,
        k,
    );
    println!("reference (midpoint, dt = 1/1200, 100 rounds): f = {f_ref:.3} Hz, amplitude/cycle = {r_ref:.3}, settled/static = {sag_ref:.3}");
    println!("| scheme | global | dt | rounds | accel | f (Hz) | f err | amplitude/cycle | mean of 2–4 s / static |");
    println!("|---|---|---|---:|---|---:|---:|---:|---:|");
    for scheme in [Scheme::ImplicitEuler, Scheme::Midpoint] {
        for (global, rounds, accel) in [
            (GlobalStep::Direct, 200, Acceleration::None),
            (GlobalStep::Direct, 20, Acceleration::None),
            (GlobalStep::Direct, 10, Acceleration::None),
            (GlobalStep::Direct, 10, Acceleration::Anderson { depth: 5 }),
            (GlobalStep::Direct, 5, Acceleration::Anderson { depth: 5 }),
            (GlobalStep::Direct, 3, Acceleration::None),
            (GlobalStep::Jacobi, 20, Acceleration::Anderson { depth: 5 }),
            (GlobalStep::Jacobi, 20, Acceleration::Chebyshev { rho: 0.9 }),
        ] {
            let (f, r, sag) = response(scheme, 1.0 / 60.0, rounds, accel, global, k);
            println!(
                "| {} | {} | 1/60 | {rounds} | {} | {f:.3} | {:+.1}% | {r:.3} | {sag:.3} |",
                scheme.name(),
                global.name(),
                accel.name(),
                100.0 * (f / f_ref - 1.0)
            );
        }
    }
}
