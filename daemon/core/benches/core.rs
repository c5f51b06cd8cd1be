//! Criterion benchmarks of the control core; targets (median, this machine) in BENCHMARKS.md:
//! IK ≤ 200 ns, warm FK ≤ 2 µs, one fuzzy inference ≤ 300 ns, one controller step for 3 motors
//! (IK + 3 fuzzy PD + warm FK) ≤ 3 µs. Run: `cargo bench -p hiprehab-core --bench core`.

use criterion::{criterion_group, criterion_main, Criterion};
use hiprehab_core::controller::{ControllerConfig, MotorController};
use hiprehab_core::fuzzy;
use hiprehab_core::kinematics::{FkMethod, GeometryConfig, Leg, Mechanism, Pose};
use hiprehab_core::plant::{MotorPlant, PlantConfig};
use std::hint::black_box;

fn benches(c: &mut Criterion) {
    let mech = Mechanism::new(&GeometryConfig::default(), Leg::Right);
    let pose = Pose::from_deg(20.0, -10.0, 15.0);
    let joints = mech.ik(&pose).unwrap().theta_rad;
    let near = Pose::from_deg(20.05, -10.05, 15.05);

    c.bench_function("ik_3_joints", |b| b.iter(|| mech.ik(black_box(&pose))));
    c.bench_function("fk_warm_newton", |b| {
        b.iter(|| mech.fk(black_box(&joints), black_box(&near), FkMethod::Newton))
    });
    c.bench_function("fk_warm_broyden", |b| {
        b.iter(|| mech.fk(black_box(&joints), black_box(&near), FkMethod::Broyden))
    });
    let mut k = 0u32;
    c.bench_function("fuzzy_infer_both_outputs", |b| {
        b.iter(|| {
            k = k.wrapping_add(1);
            let e = ((k % 61) as f64) * 0.1 - 3.0;
            fuzzy::infer(black_box(e), black_box(-0.7 * e + 0.3))
        })
    });
    let cfg = ControllerConfig::default();
    let mut ctrls = [
        MotorController::new(cfg, 0.001),
        MotorController::new(cfg, 0.001),
        MotorController::new(cfg, 0.001),
    ];
    let mut guess = pose;
    let mut t = 0.0f64;
    c.bench_function("controller_step_3_motors_ik_fuzzy_pd_warm_fk", |b| {
        b.iter(|| {
            t += 0.001;
            let p = Pose::new(
                0.3 * (std::f64::consts::TAU * t).sin(),
                0.1 * (3.0 * t).sin(),
                0.05,
            );
            let ik = mech.ik(black_box(&p)).unwrap();
            let mut meas = [0.0; 3];
            for i in 0..3 {
                meas[i] = ik.theta_rad[i] - 0.001;
                black_box(ctrls[i].step(ik.theta_rad[i], 0.0, meas[i]));
            }
            let fk = mech.fk(&meas, &guess, FkMethod::Newton).unwrap();
            guess = fk.pose;
            fk
        })
    });
    let mut plant = MotorPlant::new(PlantConfig::default());
    c.bench_function("plant_step_1ms_100_substeps", |b| {
        b.iter(|| plant.step(black_box(6.0), 0.001, 0.0))
    });
}

criterion_group!(core, benches);
criterion_main!(core);
