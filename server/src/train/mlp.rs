//! A small, hand-written, deterministic trainer for the seed's ReLU MLP (seed Sec. 4.1: ReLU, Adam,
//! mean squared error), in f64, single-threaded, with early stopping on a validation set.
//!
//! Why not candle: the network is tiny (12-64-64-3, ~5k parameters) and the data set is a few tens of
//! thousands of states, so a tensor library buys no speed; it costs build time on this 2-core CI
//! (measured: see `models/README.md`, "Why a hand-written trainer"), and candle's CPU kernels
//! (gemm, rayon) do not promise bit-identical results run to run. This module promises exactly that:
//! same data, same seed -> same weights, bit for bit, because every sum runs in one fixed order.
//!
//! Owns: initialisation, forward/backward, Adam, mini-batching, early stopping. Knows nothing about
//! balls: inputs and targets arrive normalised; the result is the predictor's [`Mlp`].
use balltraj_predictor::model::Mlp;
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng, seq::SliceRandom};
use rand_chacha::ChaCha8Rng;

/// Hyper-parameters of one training run.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpParams {
    /// Widths of the hidden ReLU layers (seed Fig. 8 shows a small MLP; we use 64, 64).
    pub hidden: Vec<usize>,
    /// Adam step size.
    pub learning_rate: f64,
    /// Samples per Adam step.
    pub batch_size: usize,
    /// Upper bound on epochs.
    pub max_epochs: usize,
    /// Early stopping: epochs without a new best validation loss before stopping.
    pub patience: usize,
    /// Seed of initialisation and shuffling.
    pub seed: u64,
}

impl Default for MlpParams {
    fn default() -> Self {
        Self {
            hidden: vec![64, 64],
            learning_rate: 1e-3,
            batch_size: 64,
            max_epochs: 300,
            patience: 30,
            seed: 0,
        }
    }
}

/// Samples as flat row-major rows: `inputs.len() == n * n_in`, `targets.len() == n * n_out`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Samples {
    pub n_in: usize,
    pub n_out: usize,
    pub inputs: Vec<f64>,
    pub targets: Vec<f64>,
}

impl Samples {
    pub fn new(n_in: usize, n_out: usize) -> Self {
        Self {
            n_in,
            n_out,
            inputs: Vec::new(),
            targets: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.inputs.len().checked_div(self.n_in).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn push(&mut self, input: &[f64], target: &[f64]) {
        debug_assert_eq!(input.len(), self.n_in);
        debug_assert_eq!(target.len(), self.n_out);
        self.inputs.extend_from_slice(input);
        self.targets.extend_from_slice(target);
    }

    fn input(&self, i: usize) -> &[f64] {
        &self.inputs[i * self.n_in..(i + 1) * self.n_in]
    }

    fn target(&self, i: usize) -> &[f64] {
        &self.targets[i * self.n_out..(i + 1) * self.n_out]
    }
}

/// Why training could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MlpError {
    #[error("no training samples")]
    NoTrainingSamples,
    #[error("no validation samples")]
    NoValidationSamples,
    #[error("samples have {got} inputs/outputs, expected {expected}")]
    Shape { expected: String, got: String },
    #[error("invalid hyper-parameter: {0}")]
    Params(String),
    #[error("training diverged at epoch {epoch} (loss is not finite)")]
    Diverged { epoch: usize },
}

/// One dense layer, weights row-major `n_out x n_in`.
#[derive(Debug, Clone, PartialEq)]
struct Layer {
    n_in: usize,
    n_out: usize,
    w: Vec<f64>,
    b: Vec<f64>,
}

/// The network as flat layers; `forward` is the same math as the predictor's inference.
#[derive(Debug, Clone, PartialEq)]
pub struct Network {
    layers: Vec<Layer>,
}

impl Network {
    /// He-uniform initialisation for the ReLU layers, Glorot-uniform for the linear output; biases 0.
    fn init(n_in: usize, hidden: &[usize], n_out: usize, rng: &mut ChaCha8Rng) -> Self {
        let mut widths = Vec::with_capacity(hidden.len() + 2);
        widths.push(n_in);
        widths.extend_from_slice(hidden);
        widths.push(n_out);
        let last = widths.len() - 2;
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let (a, b) = (w[0], w[1]);
                let bound = if i == last {
                    (6.0 / (a + b) as f64).sqrt()
                } else {
                    (6.0 / a as f64).sqrt()
                };
                let weights = (0..a * b)
                    .map(|_| rng.random_range(-bound..bound))
                    .collect();
                Layer {
                    n_in: a,
                    n_out: b,
                    w: weights,
                    b: vec![0.0; b],
                }
            })
            .collect();
        Self { layers }
    }

    fn n_params(&self) -> usize {
        self.layers.iter().map(|l| l.w.len() + l.b.len()).sum()
    }

    /// Forward pass keeping every layer's activations (post-ReLU for hidden layers) in `acts`.
    fn forward_keep(&self, x: &[f64], acts: &mut [Vec<f64>]) {
        acts[0].clear();
        acts[0].extend_from_slice(x);
        let n = self.layers.len();
        for (li, layer) in self.layers.iter().enumerate() {
            let (head, tail) = acts.split_at_mut(li + 1);
            let input = &head[li];
            let out = &mut tail[0];
            out.clear();
            for o in 0..layer.n_out {
                let row = &layer.w[o * layer.n_in..(o + 1) * layer.n_in];
                let mut s = layer.b[o];
                for (wi, xi) in row.iter().zip(input.iter()) {
                    s += wi * xi;
                }
                out.push(if li + 1 < n { s.max(0.0) } else { s });
            }
        }
    }

    /// Output of the network for one input.
    pub fn forward(&self, x: &[f64]) -> Vec<f64> {
        let mut acts = self.activation_buffers();
        self.forward_keep(x, &mut acts);
        acts.pop().unwrap_or_default()
    }

    fn activation_buffers(&self) -> Vec<Vec<f64>> {
        let mut acts = Vec::with_capacity(self.layers.len() + 1);
        acts.push(Vec::with_capacity(
            self.layers.first().map_or(0, |l| l.n_in),
        ));
        for l in &self.layers {
            acts.push(Vec::with_capacity(l.n_out));
        }
        acts
    }

    /// Mean over samples and outputs of the squared error.
    pub fn mse(&self, data: &Samples) -> f64 {
        if data.is_empty() {
            return f64::NAN;
        }
        let mut acts = self.activation_buffers();
        let mut total = 0.0;
        for i in 0..data.len() {
            self.forward_keep(data.input(i), &mut acts);
            let out = &acts[acts.len() - 1];
            for (y, t) in out.iter().zip(data.target(i)) {
                total += (y - t) * (y - t);
            }
        }
        total / (data.len() * data.n_out) as f64
    }

    /// Adds d(loss)/d(params) of one sample into `grad` (flattened layer by layer: w then b);
    /// `scale` multiplies the per-sample MSE gradient. Returns the sample's squared error sum.
    fn backward_add(
        &self,
        x: &[f64],
        t: &[f64],
        scale: f64,
        acts: &mut [Vec<f64>],
        deltas: &mut [Vec<f64>],
        grad: &mut [f64],
    ) -> f64 {
        self.forward_keep(x, acts);
        let n = self.layers.len();
        let out = &acts[n];
        let mut sq = 0.0;
        deltas[n - 1].clear();
        for (y, ti) in out.iter().zip(t) {
            sq += (y - ti) * (y - ti);
            deltas[n - 1].push(2.0 * (y - ti) * scale);
        }
        // Offsets of each layer's parameters in the flat gradient.
        let mut offsets = Vec::with_capacity(n);
        let mut off = 0;
        for l in &self.layers {
            offsets.push(off);
            off += l.w.len() + l.b.len();
        }
        for li in (0..n).rev() {
            let layer = &self.layers[li];
            let input = &acts[li];
            let base = offsets[li];
            {
                let delta = &deltas[li];
                for o in 0..layer.n_out {
                    let d = delta[o];
                    if d == 0.0 {
                        continue;
                    }
                    let g = &mut grad[base + o * layer.n_in..base + (o + 1) * layer.n_in];
                    for (gi, xi) in g.iter_mut().zip(input.iter()) {
                        *gi += d * xi;
                    }
                    grad[base + layer.w.len() + o] += d;
                }
            }
            if li > 0 {
                // delta of the previous (hidden, ReLU) layer: W^T delta, masked by ReLU'(activation > 0).
                let (lower, upper) = deltas.split_at_mut(li);
                let prev = &mut lower[li - 1];
                let delta = &upper[0];
                prev.clear();
                prev.resize(layer.n_in, 0.0);
                for (o, &d) in delta.iter().enumerate().take(layer.n_out) {
                    if d == 0.0 {
                        continue;
                    }
                    let row = &layer.w[o * layer.n_in..(o + 1) * layer.n_in];
                    for (p, wi) in prev.iter_mut().zip(row) {
                        *p += wi * d;
                    }
                }
                for (p, a) in prev.iter_mut().zip(input.iter()) {
                    if *a <= 0.0 {
                        *p = 0.0;
                    }
                }
            }
        }
        sq
    }

    fn params_mut(&mut self) -> impl Iterator<Item = &mut f64> {
        self.layers
            .iter_mut()
            .flat_map(|l| l.w.iter_mut().chain(l.b.iter_mut()))
    }

    /// The network in the predictor's format.
    pub fn to_mlp(&self) -> Mlp {
        Mlp {
            weights: self
                .layers
                .iter()
                .map(|l| DMatrix::from_row_slice(l.n_out, l.n_in, &l.w))
                .collect(),
            biases: self
                .layers
                .iter()
                .map(|l| DVector::from_column_slice(&l.b))
                .collect(),
        }
    }
}

/// What a training run produced.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainedNetwork {
    /// The weights of the epoch with the lowest validation loss.
    pub network: Network,
    pub best_epoch: usize,
    pub epochs_run: usize,
    /// Normalised MSE at the best epoch.
    pub train_mse: f64,
    pub val_mse: f64,
}

/// Trains with Adam on mini-batches, shuffled per epoch by a ChaCha8 generator seeded from
/// `params.seed`, and keeps the weights of the best validation epoch. `on_epoch(epoch, train, val)` is
/// called after every epoch (progress reporting).
pub fn train(
    train: &Samples,
    val: &Samples,
    params: &MlpParams,
    on_epoch: &mut dyn FnMut(usize, f64, f64),
) -> Result<TrainedNetwork, MlpError> {
    if train.is_empty() {
        return Err(MlpError::NoTrainingSamples);
    }
    if val.is_empty() {
        return Err(MlpError::NoValidationSamples);
    }
    if val.n_in != train.n_in || val.n_out != train.n_out || train.n_in == 0 || train.n_out == 0 {
        return Err(MlpError::Shape {
            expected: format!("{}/{}", train.n_in, train.n_out),
            got: format!("{}/{}", val.n_in, val.n_out),
        });
    }
    if params.batch_size == 0 || params.max_epochs == 0 || params.hidden.contains(&0) {
        return Err(MlpError::Params(
            "batch_size, max_epochs and hidden widths must be positive".into(),
        ));
    }
    if !(params.learning_rate.is_finite() && params.learning_rate > 0.0) {
        return Err(MlpError::Params(format!(
            "learning_rate {} must be positive",
            params.learning_rate
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let mut net = Network::init(train.n_in, &params.hidden, train.n_out, &mut rng);
    let n_params = net.n_params();
    let (beta1, beta2, eps) = (0.9_f64, 0.999_f64, 1e-8_f64);
    let mut m = vec![0.0; n_params];
    let mut v = vec![0.0; n_params];
    let mut grad = vec![0.0; n_params];
    let mut step: i32 = 0;
    let mut acts = net.activation_buffers();
    let mut deltas: Vec<Vec<f64>> = net
        .layers
        .iter()
        .map(|l| Vec::with_capacity(l.n_out))
        .collect();
    let mut order: Vec<usize> = (0..train.len()).collect();

    let mut best = (net.clone(), 0usize, f64::INFINITY, f64::INFINITY);
    let mut epochs_run = 0;
    for epoch in 1..=params.max_epochs {
        epochs_run = epoch;
        order.shuffle(&mut rng);
        let mut sq_total = 0.0;
        for batch in order.chunks(params.batch_size) {
            grad.iter_mut().for_each(|g| *g = 0.0);
            let scale = 1.0 / (batch.len() * train.n_out) as f64;
            for &i in batch {
                sq_total += net.backward_add(
                    train.input(i),
                    train.target(i),
                    scale,
                    &mut acts,
                    &mut deltas,
                    &mut grad,
                );
            }
            step = step.saturating_add(1);
            let bc1 = 1.0 - beta1.powi(step);
            let bc2 = 1.0 - beta2.powi(step);
            for (((p, g), mi), vi) in net
                .params_mut()
                .zip(&grad)
                .zip(m.iter_mut())
                .zip(v.iter_mut())
            {
                *mi = beta1 * *mi + (1.0 - beta1) * g;
                *vi = beta2 * *vi + (1.0 - beta2) * g * g;
                *p -= params.learning_rate * (*mi / bc1) / ((*vi / bc2).sqrt() + eps);
            }
        }
        let train_mse = sq_total / (train.len() * train.n_out) as f64;
        let val_mse = net.mse(val);
        if !train_mse.is_finite() || !val_mse.is_finite() {
            return Err(MlpError::Diverged { epoch });
        }
        on_epoch(epoch, train_mse, val_mse);
        if val_mse < best.3 {
            best = (net.clone(), epoch, train_mse, val_mse);
        } else if epoch - best.1 >= params.patience {
            break;
        }
    }
    let (network, best_epoch, _, val_mse) = best;
    // Report the best network's training loss without dropout-style noise of the running average.
    let train_mse = network.mse(train);
    Ok(TrainedNetwork {
        network,
        best_epoch,
        epochs_run,
        train_mse,
        val_mse,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// y = (x0 - x1, 0.5 x0 x1) on [-1, 1]^2: learnable by a ReLU net, not by a linear map.
    fn toy(n: usize, seed: u64) -> Samples {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut s = Samples::new(2, 2);
        for _ in 0..n {
            let a: f64 = rng.random_range(-1.0..1.0);
            let b: f64 = rng.random_range(-1.0..1.0);
            s.push(&[a, b], &[a - b, 0.5 * a * b]);
        }
        s
    }

    fn params() -> MlpParams {
        MlpParams {
            hidden: vec![16, 16],
            learning_rate: 3e-3,
            batch_size: 32,
            max_epochs: 150,
            patience: 20,
            seed: 7,
        }
    }

    #[test]
    fn learns_a_nonlinear_map() {
        let (tr, va) = (toy(800, 1), toy(200, 2));
        // Predicting the mean scores the targets' variance: (2/3 + 1/36) / 2 ~ 0.35.
        let out = train(&tr, &va, &params(), &mut |_, _, _| {}).expect("trains");
        assert!(out.val_mse < 0.01, "validation mse {}", out.val_mse);
        assert!(out.best_epoch >= 1 && out.best_epoch <= out.epochs_run);
    }

    #[test]
    fn same_data_and_seed_give_bit_identical_weights() {
        let (tr, va) = (toy(300, 1), toy(100, 2));
        let p = MlpParams {
            max_epochs: 20,
            ..params()
        };
        let a = train(&tr, &va, &p, &mut |_, _, _| {}).expect("trains");
        let b = train(&tr, &va, &p, &mut |_, _, _| {}).expect("trains");
        assert_eq!(a.network, b.network);
        let c = train(&tr, &va, &MlpParams { seed: 8, ..p }, &mut |_, _, _| {}).expect("trains");
        assert_ne!(a.network, c.network);
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut net = Network::init(3, &[5, 4], 2, &mut rng);
        // Non-zero biases so that no ReLU sits exactly at its kink.
        for (i, p) in net.params_mut().enumerate() {
            *p += 0.01 * (i as f64).sin();
        }
        let x = [0.3, -0.7, 0.9];
        let t = [0.2, -0.4];
        let mut acts = net.activation_buffers();
        let mut deltas: Vec<Vec<f64>> = net
            .layers
            .iter()
            .map(|l| Vec::with_capacity(l.n_out))
            .collect();
        let mut grad = vec![0.0; net.n_params()];
        net.backward_add(&x, &t, 0.5, &mut acts, &mut deltas, &mut grad);
        let loss = |n: &Network| {
            let y = n.forward(&x);
            0.5 * y
                .iter()
                .zip(&t)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>()
        };
        let h = 1e-6;
        for (k, &g) in grad.iter().enumerate() {
            let mut plus = net.clone();
            *plus.params_mut().nth(k).expect("index in range") += h;
            let mut minus = net.clone();
            *minus.params_mut().nth(k).expect("index in range") -= h;
            let fd = (loss(&plus) - loss(&minus)) / (2.0 * h);
            assert!(
                (fd - g).abs() < 1e-6,
                "param {k}: analytic {g} vs numeric {fd}"
            );
        }
    }

    #[test]
    fn to_mlp_matches_forward() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let net = Network::init(3, &[6], 2, &mut rng);
        let mlp = net.to_mlp();
        let x = [0.5, -1.0, 2.0];
        let mut h = &mlp.weights[0] * DVector::from_column_slice(&x) + &mlp.biases[0];
        h.iter_mut().for_each(|v| *v = v.max(0.0));
        let y = &mlp.weights[1] * h + &mlp.biases[1];
        let f = net.forward(&x);
        for i in 0..2 {
            assert!((y[i] - f[i]).abs() < 1e-12);
        }
    }

    #[test]
    fn rejects_empty_and_bad_params() {
        let tr = toy(10, 1);
        assert_eq!(
            train(&Samples::new(2, 2), &tr, &params(), &mut |_, _, _| {}),
            Err(MlpError::NoTrainingSamples)
        );
        assert_eq!(
            train(&tr, &Samples::new(2, 2), &params(), &mut |_, _, _| {}),
            Err(MlpError::NoValidationSamples)
        );
        let bad = MlpParams {
            batch_size: 0,
            ..params()
        };
        assert!(matches!(
            train(&tr, &tr, &bad, &mut |_, _, _| {}),
            Err(MlpError::Params(_))
        ));
    }
}
