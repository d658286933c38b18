//! The policy network the trainer fits, with its own forward and backward passes: four
//! stride-2 convolutions (ReLU) whose last feature map is flattened (it keeps *where* things
//! are in the image, which a pushing policy needs and a global pool throws away), a
//! 128-feature layer, then one small MLP head per output the labels carry (translation
//! always; rotation and gripper when the shards have them), as the method describes.
//!
//! Every parameter lives in one flat `f32` vector (`Layout` says where each tensor is), so
//! the optimiser, the checkpoint and the ONNX writer each see one slice. Convolutions run as
//! im2col + `matrixmultiply::sgemm`; a sample's gradient never depends on the other samples
//! of its batch or on the thread that computed it (see `gradient`).

use serde::{Deserialize, Serialize};

use crate::rng::SplitMix64;

/// `(out_channels, kernel, padding)` of each convolution; every one has stride 2.
pub const CONVS: [(usize, usize, usize); 4] = [(16, 5, 2), (32, 3, 1), (64, 3, 1), (64, 3, 1)];
pub const STRIDE: usize = 2;
/// Width of the layer after the flattened feature map.
pub const TRUNK_FEATURES: usize = 128;
/// Hidden width of each head.
pub const HEAD_HIDDEN: usize = 64;
/// The smallest input side: the trunk's total stride.
pub const MIN_INPUT: usize = 16;

/// An output head of the policy, in the contract's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Head {
    Translation,
    Rotation,
    Gripper,
}

impl Head {
    pub fn name(self) -> &'static str {
        match self {
            Head::Translation => "translation",
            Head::Rotation => "rotation",
            Head::Gripper => "gripper",
        }
    }

    pub fn width(self) -> usize {
        match self {
            Head::Translation | Head::Rotation => 3,
            Head::Gripper => 1,
        }
    }
}

/// Which optional heads the network has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Heads {
    pub rotation: bool,
    pub gripper: bool,
}

impl Heads {
    /// The heads present, in the contract's order.
    pub fn list(self) -> Vec<Head> {
        let mut heads = vec![Head::Translation];
        if self.rotation {
            heads.push(Head::Rotation);
        }
        if self.gripper {
            heads.push(Head::Gripper);
        }
        heads
    }
}

/// A dense layer's place in the parameter vector: `weight` is `[out, in]` row-major.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dense {
    pub input: usize,
    pub output: usize,
    pub weight: usize,
    pub bias: usize,
}

/// A convolution's shape and place: `weight` is `[out, in * k * k]` row-major.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv {
    pub input: usize,
    pub output: usize,
    pub kernel: usize,
    pub pad: usize,
    /// Input side; the output side is `(side + 2 pad - kernel) / 2 + 1`.
    pub side: usize,
    pub weight: usize,
    pub bias: usize,
}

impl Conv {
    pub fn out_side(&self) -> usize {
        (self.side + 2 * self.pad - self.kernel) / STRIDE + 1
    }

    fn patch(&self) -> usize {
        self.input * self.kernel * self.kernel
    }
}

/// Where every tensor of the network is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    pub side: usize,
    pub convs: Vec<Conv>,
    pub trunk: Dense,
    /// Per head: hidden layer, output layer.
    pub heads: Vec<(Head, Dense, Dense)>,
    pub parameters: usize,
}

impl Layout {
    pub fn new(side: usize, heads: Heads) -> Layout {
        let mut next = 0;
        let mut take = |n: usize| {
            let at = next;
            next += n;
            at
        };
        let mut convs = Vec::new();
        let (mut channels, mut s) = (3, side);
        for (output, kernel, pad) in CONVS {
            let weight = take(output * channels * kernel * kernel);
            let conv = Conv {
                input: channels,
                output,
                kernel,
                pad,
                side: s,
                weight,
                bias: take(output),
            };
            s = conv.out_side();
            channels = output;
            convs.push(conv);
        }
        let mut dense = |input: usize, output: usize| Dense {
            input,
            output,
            weight: take(input * output),
            bias: take(output),
        };
        let trunk = dense(channels * s * s, TRUNK_FEATURES);
        let heads = heads
            .list()
            .into_iter()
            .map(|h| {
                (
                    h,
                    dense(TRUNK_FEATURES, HEAD_HIDDEN),
                    dense(HEAD_HIDDEN, h.width()),
                )
            })
            .collect();
        Layout {
            side,
            convs,
            trunk,
            heads,
            parameters: next,
        }
    }

    /// Seeded initial weights: Kaiming-uniform for layers followed by a ReLU, a smaller
    /// uniform (1/sqrt(fan-in)) for the heads' outputs; biases zero.
    pub fn init(&self, seed: u64) -> Vec<f32> {
        let mut params = vec![0.0f32; self.parameters];
        let mut rng = SplitMix64::derive(seed, 0x7261_696e);
        let mut fill = |at: usize, n: usize, bound: f64| {
            for p in &mut params[at..at + n] {
                *p = rng.uniform(-bound, bound) as f32;
            }
        };
        for c in &self.convs {
            fill(
                c.weight,
                c.output * c.patch(),
                (6.0 / c.patch() as f64).sqrt(),
            );
        }
        let t = &self.trunk;
        fill(t.weight, t.input * t.output, (6.0 / t.input as f64).sqrt());
        for (_, hidden, out) in &self.heads {
            fill(
                hidden.weight,
                hidden.input * hidden.output,
                (6.0 / hidden.input as f64).sqrt(),
            );
            fill(
                out.weight,
                out.input * out.output,
                (1.0 / out.input as f64).sqrt(),
            );
        }
        params
    }
}

/// `c = a * b (+ c when accumulate)` for row-major `a: [m, k]`, `b: [k, n]`, `c: [m, n]`,
/// with strides given so transposed views need no copy.
#[expect(
    clippy::too_many_arguments,
    reason = "matrixmultiply's GEMM signature: sizes, scalars, and each matrix with its strides"
)]
fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    (a_row, a_col): (isize, isize),
    b: &[f32],
    (b_row, b_col): (isize, isize),
    c: &mut [f32],
    accumulate: bool,
) {
    assert!(m * n <= c.len(), "gemm output too small");
    let beta = if accumulate { 1.0 } else { 0.0 };
    // SAFETY: the strides describe views inside `a`, `b` and `c` (checked by the callers'
    // shapes; `c` also above), and `c` does not alias `a` or `b` (distinct borrows).
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            a_row,
            a_col,
            b.as_ptr(),
            b_row,
            b_col,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// Calls `f(column_index, input_index)` for every tap of the convolution that lands inside
/// the input (padding taps read zero and are skipped): im2col and its adjoint share it.
fn for_each_tap(conv: &Conv, mut f: impl FnMut(usize, usize)) {
    let (side, out, k) = (conv.side, conv.out_side(), conv.kernel);
    let positions = out * out;
    for c in 0..conv.input {
        for ky in 0..k {
            for kx in 0..k {
                let row = ((c * k + ky) * k + kx) * positions;
                for oy in 0..out {
                    let iy = (oy * STRIDE + ky) as isize - conv.pad as isize;
                    if iy < 0 || iy >= side as isize {
                        continue;
                    }
                    for ox in 0..out {
                        let ix = (ox * STRIDE + kx) as isize - conv.pad as isize;
                        if ix >= 0 && ix < side as isize {
                            f(
                                row + oy * out + ox,
                                (c * side + iy as usize) * side + ix as usize,
                            );
                        }
                    }
                }
            }
        }
    }
}

fn im2col(conv: &Conv, x: &[f32], cols: &mut Vec<f32>) {
    cols.clear();
    cols.resize(conv.patch() * conv.out_side() * conv.out_side(), 0.0);
    for_each_tap(conv, |col, input| cols[col] = x[input]);
}

fn col2im(conv: &Conv, dcols: &[f32], dx: &mut [f32]) {
    dx.fill(0.0);
    for_each_tap(conv, |col, input| dx[input] += dcols[col]);
}

fn conv_forward(conv: &Conv, params: &[f32], x: &[f32], cols: &mut Vec<f32>) -> Vec<f32> {
    im2col(conv, x, cols);
    let positions = conv.out_side() * conv.out_side();
    let patch = conv.patch();
    let mut y = vec![0.0f32; conv.output * positions];
    for (o, row) in y.chunks_exact_mut(positions).enumerate() {
        row.fill(params[conv.bias + o]);
    }
    let w = &params[conv.weight..conv.weight + conv.output * patch];
    gemm(
        conv.output,
        patch,
        positions,
        w,
        (patch as isize, 1),
        cols,
        (positions as isize, 1),
        &mut y,
        true,
    );
    y
}

fn dense_forward(layer: &Dense, params: &[f32], x: &[f32]) -> Vec<f32> {
    let mut y = params[layer.bias..layer.bias + layer.output].to_vec();
    let w = &params[layer.weight..layer.weight + layer.input * layer.output];
    gemm(
        layer.output,
        layer.input,
        1,
        w,
        (layer.input as isize, 1),
        x,
        (1, 1),
        &mut y,
        true,
    );
    y
}

fn relu(v: &mut [f32]) {
    for x in v {
        *x = x.max(0.0);
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// What the forward pass keeps for the backward pass.
struct Trace {
    /// im2col matrix of each convolution's input.
    cols: Vec<Vec<f32>>,
    /// Each convolution's output after its ReLU.
    conv_out: Vec<Vec<f32>>,
    trunk_out: Vec<f32>,
    head_hidden: Vec<Vec<f32>>,
}

/// The outputs of one sample, head by head in the layout's order (gripper after its sigmoid).
pub type Outputs = Vec<Vec<f32>>;

fn forward_traced(layout: &Layout, params: &[f32], image: &[f32]) -> (Outputs, Trace) {
    let mut trace = Trace {
        cols: Vec::new(),
        conv_out: Vec::new(),
        trunk_out: Vec::new(),
        head_hidden: Vec::new(),
    };
    let mut x = image.to_vec();
    for conv in &layout.convs {
        let mut cols = Vec::new();
        let mut y = conv_forward(conv, params, &x, &mut cols);
        relu(&mut y);
        trace.cols.push(cols);
        trace.conv_out.push(y.clone());
        x = y;
    }
    let mut trunk = dense_forward(&layout.trunk, params, &x);
    relu(&mut trunk);
    let mut outputs = Vec::new();
    for (head, hidden, out) in &layout.heads {
        let mut h = dense_forward(hidden, params, &trunk);
        relu(&mut h);
        let mut y = dense_forward(out, params, &h);
        if *head == Head::Gripper {
            y.iter_mut().for_each(|v| *v = sigmoid(*v));
        }
        trace.head_hidden.push(h);
        outputs.push(y);
    }
    trace.trunk_out = trunk;
    (outputs, trace)
}

/// The network's outputs for one normalised `[3, side, side]` image.
pub fn forward(layout: &Layout, params: &[f32], image: &[f32]) -> Outputs {
    forward_traced(layout, params, image).0
}

/// `grad += d loss / d params` for one sample, where `d_outputs` is the loss's gradient with
/// respect to each head's output (after the gripper's sigmoid).
fn backward(
    layout: &Layout,
    params: &[f32],
    image: &[f32],
    outputs: &Outputs,
    trace: &Trace,
    d_outputs: &Outputs,
    grad: &mut [f32],
) {
    let mut d_trunk = vec![0.0f32; TRUNK_FEATURES];
    for (i, (head, hidden, out)) in layout.heads.iter().enumerate() {
        let mut dy = d_outputs[i].clone();
        if *head == Head::Gripper {
            for (d, p) in dy.iter_mut().zip(&outputs[i]) {
                *d *= p * (1.0 - p);
            }
        }
        let h = &trace.head_hidden[i];
        let mut dh = dense_backward(out, params, h, &dy, grad);
        relu_backward(&mut dh, h);
        let dt = dense_backward(hidden, params, &trace.trunk_out, &dh, grad);
        d_trunk.iter_mut().zip(dt).for_each(|(a, b)| *a += b);
    }
    relu_backward(&mut d_trunk, &trace.trunk_out);
    let last = trace.conv_out.len() - 1;
    let mut dx = dense_backward(&layout.trunk, params, &trace.conv_out[last], &d_trunk, grad);
    for (i, conv) in layout.convs.iter().enumerate().rev() {
        relu_backward(&mut dx, &trace.conv_out[i]);
        let input: &[f32] = if i == 0 {
            image
        } else {
            &trace.conv_out[i - 1]
        };
        dx = conv_backward(conv, params, input.len(), &trace.cols[i], &dx, grad, i > 0);
    }
}

fn relu_backward(d: &mut [f32], activated: &[f32]) {
    for (g, a) in d.iter_mut().zip(activated) {
        if *a <= 0.0 {
            *g = 0.0;
        }
    }
}

/// Accumulates the layer's weight and bias gradients; returns the input's gradient.
fn dense_backward(
    layer: &Dense,
    params: &[f32],
    x: &[f32],
    dy: &[f32],
    grad: &mut [f32],
) -> Vec<f32> {
    let (n_in, n_out) = (layer.input, layer.output);
    let gw = &mut grad[layer.weight..layer.weight + n_in * n_out];
    // dW[out, in] += dy[out] x[in]
    gemm(n_out, 1, n_in, dy, (1, 1), x, (n_in as isize, 1), gw, true);
    for (g, d) in grad[layer.bias..layer.bias + n_out].iter_mut().zip(dy) {
        *g += d;
    }
    let w = &params[layer.weight..layer.weight + n_in * n_out];
    let mut dx = vec![0.0f32; n_in];
    // dx[in] = W^T[in, out] dy[out]
    gemm(
        n_in,
        n_out,
        1,
        w,
        (1, n_in as isize),
        dy,
        (1, 1),
        &mut dx,
        false,
    );
    dx
}

fn conv_backward(
    conv: &Conv,
    params: &[f32],
    input_len: usize,
    cols: &[f32],
    dy: &[f32],
    grad: &mut [f32],
    need_input: bool,
) -> Vec<f32> {
    let positions = conv.out_side() * conv.out_side();
    let patch = conv.patch();
    let gw = &mut grad[conv.weight..conv.weight + conv.output * patch];
    // dW[out, patch] += dy[out, pos] cols^T[pos, patch]
    gemm(
        conv.output,
        positions,
        patch,
        dy,
        (positions as isize, 1),
        cols,
        (1, positions as isize),
        gw,
        true,
    );
    for (o, g) in grad[conv.bias..conv.bias + conv.output]
        .iter_mut()
        .enumerate()
    {
        *g += dy[o * positions..(o + 1) * positions].iter().sum::<f32>();
    }
    if !need_input {
        return Vec::new();
    }
    let w = &params[conv.weight..conv.weight + conv.output * patch];
    let mut dcols = vec![0.0f32; patch * positions];
    // dcols[patch, pos] = W^T[patch, out] dy[out, pos]
    gemm(
        patch,
        conv.output,
        positions,
        w,
        (1, patch as isize),
        dy,
        (positions as isize, 1),
        &mut dcols,
        false,
    );
    let mut dx = vec![0.0f32; input_len];
    col2im(conv, &dcols, &mut dx);
    dx
}

/// One sample's labels, head by head in the layout's order.
pub type Targets = Vec<Vec<f32>>;

/// The L1 loss of one sample's outputs (sum over heads of the mean absolute error over the
/// head's components) and its gradient, scaled by `1 / batch` so the batch's loss is a mean.
fn l1(outputs: &Outputs, targets: &Targets, batch: usize) -> (f64, Outputs) {
    let mut loss = 0.0f64;
    let mut grads = Vec::new();
    for (y, t) in outputs.iter().zip(targets) {
        let n = y.len() as f32;
        let mut g = Vec::with_capacity(y.len());
        for (a, b) in y.iter().zip(t) {
            let d = a - b;
            loss += f64::from(d.abs() / n);
            // The subgradient at 0 is 0.
            g.push(d.signum() * f32::from(d != 0.0) / (n * batch as f32));
        }
        grads.push(g);
    }
    (loss, grads)
}

/// A sample's loss and its gradient, added into `grad`.
pub fn gradient(
    layout: &Layout,
    params: &[f32],
    image: &[f32],
    targets: &Targets,
    batch: usize,
    grad: &mut [f32],
) -> f64 {
    let (outputs, trace) = forward_traced(layout, params, image);
    let (loss, d_outputs) = l1(&outputs, targets, batch);
    backward(layout, params, image, &outputs, &trace, &d_outputs, grad);
    loss
}

/// The loss of one sample without its gradient.
pub fn loss(layout: &Layout, params: &[f32], image: &[f32], targets: &Targets) -> f64 {
    l1(&forward(layout, params, image), targets, 1).0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(layout: &Layout, seed: u64) -> (Vec<f32>, Targets) {
        let mut rng = SplitMix64::new(seed);
        let image = (0..3 * layout.side * layout.side)
            .map(|_| rng.uniform(-1.5, 1.5) as f32)
            .collect();
        let targets = layout
            .heads
            .iter()
            .map(|(h, _, _)| {
                (0..h.width())
                    .map(|_| rng.uniform(-1.0, 1.0) as f32)
                    .collect()
            })
            .collect();
        (image, targets)
    }

    /// Every parameter tensor's analytic gradient against central differences in f64 terms:
    /// the backward pass is the forward pass's derivative.
    #[test]
    fn gradients_match_finite_differences() {
        let heads = Heads {
            rotation: true,
            gripper: true,
        };
        let layout = Layout::new(16, heads);
        let params = layout.init(3);
        let (image, targets) = sample(&layout, 9);
        let mut grad = vec![0.0f32; layout.parameters];
        gradient(&layout, &params, &image, &targets, 1, &mut grad);
        // A few parameters of every tensor.
        let mut probes = Vec::new();
        for c in &layout.convs {
            probes.extend([c.weight, c.weight + 7, c.bias]);
        }
        probes.extend([layout.trunk.weight + 3, layout.trunk.bias + 1]);
        for (_, hidden, out) in &layout.heads {
            probes.extend([hidden.weight + 5, hidden.bias, out.weight + 1, out.bias]);
        }
        let mut checked = 0;
        for &p in &probes {
            let eps = 1e-3f32;
            let mut plus = params.clone();
            plus[p] += eps;
            let mut minus = params.clone();
            minus[p] -= eps;
            let numeric = (loss(&layout, &plus, &image, &targets)
                - loss(&layout, &minus, &image, &targets))
                / (2.0 * f64::from(eps));
            let analytic = f64::from(grad[p]);
            // L1 and ReLU kinks make a difference quotient wrong where one is crossed; skip
            // the (rare) probes whose two one-sided slopes disagree.
            let base = loss(&layout, &params, &image, &targets);
            let right = (loss(&layout, &plus, &image, &targets) - base) / f64::from(eps);
            let left = (base - loss(&layout, &minus, &image, &targets)) / f64::from(eps);
            if (right - left).abs() > 0.02 * (right.abs() + left.abs()) + 1e-4 {
                continue;
            }
            assert!(
                (numeric - analytic).abs() <= 5e-2 * numeric.abs().max(analytic.abs()) + 1e-3,
                "parameter {p}: numeric {numeric}, analytic {analytic}"
            );
            checked += 1;
        }
        assert!(
            checked * 4 >= probes.len() * 3,
            "only {checked} of {} probes checked",
            probes.len()
        );
    }

    #[test]
    fn layout_places_every_tensor_once() {
        let layout = Layout::new(
            64,
            Heads {
                rotation: false,
                gripper: true,
            },
        );
        assert_eq!(layout.convs.last().map(Conv::out_side), Some(4));
        assert_eq!(layout.trunk.input, 64 * 4 * 4);
        let mut spans = Vec::new();
        for c in &layout.convs {
            spans.push((c.weight, c.output * c.patch()));
            spans.push((c.bias, c.output));
        }
        for d in
            std::iter::once(&layout.trunk).chain(layout.heads.iter().flat_map(|(_, a, b)| [a, b]))
        {
            spans.push((d.weight, d.input * d.output));
            spans.push((d.bias, d.output));
        }
        spans.sort();
        let mut next = 0;
        for (at, n) in spans {
            assert_eq!(at, next);
            next += n;
        }
        assert_eq!(next, layout.parameters);
    }
}
