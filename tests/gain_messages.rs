//! Gain messages through the controller's validation (`GainsMsg::slices` → `Gains::from_slices`)
//! and swap (`Controller::set_gains`): random and adversarial messages, none invalid accepted,
//! every valid one applied; the same through the controller task's `on_gains` at 1 kHz, where
//! valid also means within the sampled-data bound (holonomic: `k1 < 2/T − 1`, in closed form);
//! and the closed loop still converges after a burst of random valid swaps.

use nalgebra::Const;
use std::f64::consts::FRAC_PI_2;

use nalgebra::SVector;
use proptest::prelude::*;

use obsloop::controller::Controller;
use obsloop::gains::Gains;
use obsloop::plant::Discrete;
use obsloop::runtime::msg::{GainOutcome, GainsMsg, MAX_DIM};
use obsloop::runtime::runner::Task;
use obsloop::runtime::tasks::ControllerTask;
use obsloop::scenario::{Scenario, SizedScenario};
use obsloop::stage::Stage;

fn holonomic() -> SizedScenario<Const<2>, Const<2>, Const<1>> {
    SizedScenario::fixed(&Scenario::load("holonomic").unwrap()).unwrap()
}

/// The paper's conditions, written independently of `Gains::new`.
fn is_valid(msg: &GainsMsg, p: usize) -> bool {
    msg.inputs as usize == p
        && (0..p).all(|i| {
            let k = [msg.k[0][i], msg.k[1][i], msg.k[2][i], msg.k[3][i]];
            k.iter().all(|v| v.is_finite())
                && k[0] >= 0.0
                && k[1] >= 0.0
                && (0.0..=FRAC_PI_2).contains(&k[3])
        })
}

fn value() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -1.0..6.0f64,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(FRAC_PI_2),
        1 => Just(FRAC_PI_2 + 1e-12),
        1 => Just(-0.0),
        1 => Just(-1e-300),
        1 => any::<f64>(),
    ]
}

/// The loop's rate in the `on_gains` test, and holonomic's bound there: `Φ = diag(1 − T(1 + k1_i))`
/// (A = 0, B = P = K = I, S = diag(k1) at worst) is stable iff `k1_i < 2/T − 1`.
const RATE_HZ: f64 = 1000.0;
const K1_MAX: f64 = 2.0 * RATE_HZ - 1.0;

/// Values around holonomic's bound at [`RATE_HZ`] as well as [`value`]'s.
fn value_near_bound() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => value(),
        2 => 1900.0..2100.0f64,
        1 => 0.0..1e6f64,
        1 => Just(5000.0),
        1 => Just(1e308),
    ]
}

fn message() -> impl Strategy<Value = GainsMsg> {
    message_of(value())
}

fn message_of(value: impl Strategy<Value = f64>) -> impl Strategy<Value = GainsMsg> {
    (
        prop_oneof![6 => Just(2u32), 1 => 0u32..40],
        // A flat vector, not nested arrays: 4 × MAX_DIM strategies as arrays overflow the stack.
        prop::collection::vec(value, 4 * MAX_DIM),
    )
        .prop_map(|(inputs, flat)| GainsMsg {
            version: 1,
            t_pub_ns: 0,
            inputs,
            _pad: 0,
            k: std::array::from_fn(|j| {
                let m = MAX_DIM;
                std::array::from_fn(|i| flat[j * m + i])
            }),
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 100_000, ..ProptestConfig::default() })]
    #[test]
    fn only_valid_gain_messages_are_applied(msg in message()) {
        let s = holonomic();
        let mut ctrl = Controller::new(s.lqr, Gains::LQR);
        let before = *ctrl.gains();
        let verdict = msg.slices().map(Gains::<Const<2>>::from_slices);
        match verdict {
            Some(Ok(g)) => {
                prop_assert!(is_valid(&msg, 2), "accepted an invalid set: {msg:?}");
                ctrl.set_gains(g);
                for j in 0..4 {
                    prop_assert_eq!(ctrl.gains().as_array()[j].as_slice(), &msg.k[j][..2]);
                }
                let mut u = SVector::<f64, 2>::zeros();
                Stage::step(&mut ctrl, &SVector::<f64, 2>::new(4.0, 3.0), &mut u);
                prop_assert!(u.iter().all(|v| v.is_finite()));
            }
            _ => {
                prop_assert!(!is_valid(&msg, 2) || msg.inputs as usize > MAX_DIM, "refused a valid set: {msg:?}");
                prop_assert_eq!(*ctrl.gains(), before);
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 100_000, ..ProptestConfig::default() })]
    #[test]
    fn the_controller_task_applies_exactly_the_valid_sets_within_the_bound(
        msg in message_of(value_near_bound())
    ) {
        // At the bound itself the verdict is rounding's: leave the last ulps out.
        prop_assume!((0..2).all(|i| {
            let k1 = msg.k[0][i];
            k1.is_nan() || (k1 - K1_MAX).abs() > 1e-6 * K1_MAX
        }));
        let s = holonomic();
        let mut task = ControllerTask::new(Controller::new(s.lqr, Gains::LQR), 1_000_000);
        let before = *task.gains();
        let within = (0..2).all(|i| msg.k[0][i] < K1_MAX);
        let valid = is_valid(&msg, 2) && within;
        let st = task.on_gains(&msg).unwrap();
        if valid {
            prop_assert_eq!(st.outcome(), Some(GainOutcome::Pending), "{}", st.reason());
            for j in 0..4 {
                prop_assert_eq!(task.gains().as_array()[j].as_slice(), &msg.k[j][..2]);
            }
        } else {
            prop_assert_eq!(st.outcome(), Some(GainOutcome::Rejected));
            prop_assert_eq!(*task.gains(), before);
            if is_valid(&msg, 2) {
                let i = (0..2).find(|&i| msg.k[0][i] >= K1_MAX).unwrap();
                let head = format!("gains.k1[{i}] = ");
                prop_assert!(st.reason().starts_with(&head), "{}", st.reason());
                prop_assert!(
                    st.reason().contains("exceeds 1999.0, the largest that keeps this loop stable at 1000 Hz"),
                    "{}", st.reason()
                );
            }
        }
    }
}

#[test]
fn closed_loop_converges_through_a_burst_of_random_valid_swaps() {
    let s = holonomic();
    let period = 1e-3;
    let disc = Discrete::new(&s.lqr.a, &s.lqr.b, 0.0, period);
    let mut ctrl = Controller::new(s.lqr, Gains::LQR);
    let mut x = s.x0;
    let mut u = SVector::<f64, 2>::zeros();
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let mut unit = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut swaps = 0;
    for tick in 0..10_000 {
        if tick < 3_000 && tick % 10 == 0 {
            let k = [
                [5.0 * unit(), 5.0 * unit()],
                [20.0 * unit(), 20.0 * unit()],
                [10.0 * unit() - 5.0, 10.0 * unit() - 5.0],
                [FRAC_PI_2 * unit(), FRAC_PI_2 * unit()],
            ];
            ctrl.set_gains(Gains::new(k).unwrap());
            swaps += 1;
        }
        Stage::step(&mut ctrl, &x, &mut u);
        x = disc.propagate(&x, &u);
        assert!(x.iter().all(|v| v.is_finite()));
    }
    assert_eq!(swaps, 300);
    assert!(x.norm() < 1e-3 * s.x0.norm(), "‖x(10 s)‖ = {}", x.norm());
}

/// Before the first set reaches the controller the gain-status board reads "no set yet"
/// (issue 29), not `rejected, version 0`: the board's initial value, and what `watch` (through
/// the bridge's `RemoteStatus`) and `export` (`GainOutcome::label`) print of it.
#[test]
fn the_gain_status_board_starts_at_no_set_yet() {
    use obsloop::runtime::msg::GainStatusMsg;
    let board = GainStatusMsg::default();
    assert_eq!(board.outcome(), Some(GainOutcome::NoSet));
    assert_eq!((board.version, board.active_version), (0, 0));
    assert_eq!(GainOutcome::NoSet.label(), "no set yet");
    assert_eq!(GainOutcome::from_u32(3), Some(GainOutcome::NoSet));
    for o in [
        GainOutcome::Rejected,
        GainOutcome::InEffect,
        GainOutcome::Pending,
    ] {
        assert_ne!(o.label(), GainOutcome::NoSet.label());
    }
    #[cfg(feature = "zenoh")]
    assert_eq!(
        obsloop::bridge::wire::RemoteStatus::from(&board).outcome,
        "no set yet"
    );
}
