//! The policy network on one core: one inference (target <= 50 us median) and one Double DQN
//! gradient step on a batch of 32, with the default widths 1524-128-64-12; and the same two for
//! EL(SI)'s transformer in its default shape (inference target <= 1 ms).

use cel_policy::dqn::{Learner, TrainConfig};
use cel_policy::features::normalise_state;
use cel_policy::model::QModel;
use cel_policy::qnet::QNetwork;
use cel_policy::transformer::{TransformerConfig, TransformerQ};
use criterion::{criterion_group, criterion_main, Criterion};
use shared_types::{NUM_ACTIONS, POLICY_STATE_DIM};

/// One inference (state normalisation included) and one batch-32 train step of `net`.
fn inference_and_train_step<N: QModel>(c: &mut Criterion, net: N, name: &str) {
    let mut scratch = net.scratch();
    let mut raw = Box::new([0.0f32; POLICY_STATE_DIM]);
    for (i, v) in raw.iter_mut().enumerate() {
        *v = ((i * 7919) % 101) as f32 / 101.0;
    }
    let mut input = Box::new([0.0f32; POLICY_STATE_DIM]);
    c.bench_function(&format!("policy/{name}inference"), |b| {
        b.iter(|| {
            normalise_state(&raw, &mut input);
            let q = net.forward(std::hint::black_box(&input[..]), &mut scratch);
            std::hint::black_box(q[0])
        })
    });
    let mut learner = Learner::new(
        net,
        TrainConfig {
            learn_start: 32,
            ..TrainConfig::default()
        },
    );
    for k in 0..2000 {
        learner.replay.push(
            &input[..],
            (k % 12) as u8,
            0.5,
            &input[..],
            k % 50 == 0,
            shared_types::NO_ACTION,
        );
    }
    c.bench_function(&format!("policy/{name}train_step_batch32"), |b| {
        b.iter(|| learner.train_step())
    });
}

fn policy(c: &mut Criterion) {
    let net = QNetwork::new(&[POLICY_STATE_DIM, 128, 64, NUM_ACTIONS], 1);
    inference_and_train_step(c, net, "");
}

fn transformer(c: &mut Criterion) {
    let net = TransformerQ::new(&TransformerConfig::default(), NUM_ACTIONS, 1).expect("shape");
    inference_and_train_step(c, net, "transformer_");
}

criterion_group!(benches, policy, transformer);
criterion_main!(benches);
