//! Backend-side feature operations on synthetic tensors with known answers.

use burn::tensor::{Device, Tensor, TensorData};
use ur2kid::features::global::{gem, global_descriptor};
use ur2kid::features::local::group_responses;
use ur2kid::matching::{MatchConfig, mutual_nearest};

fn device() -> Device {
    Device::flex()
}

fn tensor4(data: Vec<f32>, shape: [usize; 4]) -> Tensor<4> {
    Tensor::from_data(TensorData::new(data, shape), &device())
}

fn read<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().iter::<f32>().collect()
}

#[test]
fn gem_is_the_power_mean() {
    // One channel holding 1, 2, 3, 4: GeM_3 = (mean x^3)^(1/3) = 25^(1/3); p = 1 is the mean.
    let x = tensor4(vec![1.0, 2.0, 3.0, 4.0, 5.0, 5.0, 5.0, 5.0], [1, 2, 2, 2]);
    let g3 = read(gem(x.clone(), 3.0));
    assert!((g3[0] - 25f32.powf(1.0 / 3.0)).abs() < 1e-4, "{g3:?}");
    assert!((g3[1] - 5.0).abs() < 1e-4, "a constant pools to itself: {g3:?}");
    let g1 = read(gem(x, 1.0));
    assert!((g1[0] - 2.5).abs() < 1e-5);
    // Negative activations are clamped, as GeM assumes non-negative input.
    let neg = read(gem(tensor4(vec![-4.0; 4], [1, 1, 2, 2]), 3.0));
    assert!(neg[0] >= 0.0 && neg[0] < 1e-3);
}

#[test]
fn global_descriptor_is_unit_length_and_balances_levels() {
    let a = tensor4(vec![1.0; 2 * 4 * 4], [1, 2, 4, 4]);
    let b = tensor4(vec![100.0; 3 * 2 * 2], [1, 3, 2, 2]);
    let g = read(global_descriptor(&[a, b]));
    assert_eq!(g.len(), 5);
    let norm: f32 = g.iter().map(|v| v * v).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-5);
    // Each level is normalised first, so the 100x larger level does not drown the other.
    let level_a: f32 = g[..2].iter().map(|v| v * v).sum();
    assert!((level_a - 0.5).abs() < 1e-4, "{g:?}");
}

#[test]
fn group_responses_are_l2_norms_of_channel_groups() {
    // 4 channels, 1x2 map; groups {0,1} and {2,3}.
    let x = tensor4(vec![3.0, 0.0, 4.0, 0.0, 0.0, 1.0, 0.0, 2.0], [1, 4, 1, 2]);
    let r = group_responses(&x, 2);
    assert_eq!(r.dims(), [2, 1, 2]);
    assert_eq!(read(r), vec![5.0, 0.0, 0.0, 5f32.sqrt()]);
    // More groups than channels degrade to one channel per group.
    assert_eq!(group_responses(&x, 9).dims(), [4, 1, 2]);
}

fn unit_rows(rows: &[Vec<f32>]) -> Vec<f32> {
    rows.iter()
        .flat_map(|r| {
            let n = r.iter().map(|v| v * v).sum::<f32>().sqrt();
            r.iter().map(move |v| v / n)
        })
        .collect()
}

#[test]
fn mutual_nearest_neighbours_and_ratio_test() {
    let a = vec![vec![1.0, 0.0, 0.0], vec![0.0, 1.0, 0.0], vec![0.0, 0.0, 1.0], vec![0.7, 0.7, 0.0]];
    // B: a permutation of A's first three rows with noise, plus a row A3 prefers only a little
    // over B1.
    let b = vec![vec![0.05, 0.0, 1.0], vec![1.0, 0.1, 0.0], vec![0.0, 1.0, 0.08], vec![0.9, 0.4, 0.0]];
    let (a, b) = (unit_rows(&a), unit_rows(&b));
    let m = pollster::block_on(mutual_nearest(&a, &b, 3, &MatchConfig::default(), &device())).unwrap();
    let mut pairs = m.pairs.clone();
    pairs.sort();
    assert_eq!(pairs, vec![[0, 1], [1, 2], [2, 0], [3, 3]]);
    assert_eq!(m.similarity.iter().filter(|&&s| s > 0.99).count(), 3);
    // A3's distances to B3 and B1 are 0.37 and 0.67 (ratio 0.54): a 0.3 ratio drops it, the
    // clear matches (ratios under 0.25) stay.
    let strict = MatchConfig { ratio: Some(0.3), ..Default::default() };
    let m = pollster::block_on(mutual_nearest(&a, &b, 3, &strict, &device())).unwrap();
    assert!(m.pairs.len() == 3 && !m.pairs.contains(&[3, 3]), "{:?}", m.pairs);
    let empty = pollster::block_on(mutual_nearest(&a, &[], 3, &MatchConfig::default(), &device())).unwrap();
    assert!(empty.pairs.is_empty());
}
