//! The policy network the trainer fits, with its own forward and backward passes: four
//! stride-2 convolutions (ReLU) whose last feature map is flattened (it keeps *where* things
//! are in the image, which a pushing policy needs and a global pool throws away), a
//! 128-feature layer, then one small MLP head per output the labels carry (translation
//! always; rotation and gripper when the shards have them), as the method describes.
//!
//! Every parameter lives in one flat `f32` vector (`Layout` says where each tensor is), so
//! the optimiser, the checkpoint and the ONNX writer each see one slice. The passes run over
//! a chunk of samples at once: each convolution is one im2col + `matrixmultiply::sgemm` over
//! the chunk's samples (activations kept `[channel][sample][y][x]`), each dense layer one
//! GEMM, and a weight's gradient is one GEMM whose sum runs over the chunk's samples and
//! positions. `matrixmultiply` is single-threaded here and sums in an order fixed by the
//! shapes, so a chunk's gradient depends on its samples and on nothing else: the caller
//! (`fit`) fixes the chunks and the order their gradients are summed in (see
//! `chunk_gradient`).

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

/// The output columns `ox` of a stride-2 convolution whose tap `kx` lands inside a row of
/// `side` inputs: `0 <= ox * STRIDE + kx - pad < side`.
fn valid_taps(conv: &Conv, kx: usize) -> std::ops::Range<usize> {
    let (side, pad, stride) = (conv.side as isize, conv.pad as isize, STRIDE as isize);
    let offset = kx as isize - pad;
    // The first ox with ox * stride + offset >= 0, and one past the last below `side`.
    let first = (-offset).max(0).div_euclid(stride) + isize::from((-offset).max(0) % stride != 0);
    let end = (side - 1 - offset).div_euclid(stride) + 1;
    let out = conv.out_side() as isize;
    let (first, end) = (first.clamp(0, out), end.clamp(0, out));
    first as usize..end.max(first) as usize
}

/// Calls `f(column_row, input_row, taps, first)` for every row of the chunk's im2col matrix,
/// `[channel * k * k][sample][oy][ox]`, over an input `[channel][sample][y][x]`:
/// `column_row` is the row's offset in the matrix; `input_row` is the offset of the input
/// row it reads, or `None` where the row lies in the padding; `taps` are the output columns
/// `ox` that land inside that input row, output column `taps.start + i` reading input column
/// `first + i * STRIDE`. im2col and its adjoint share it.
fn for_each_row(
    conv: &Conv,
    count: usize,
    mut f: impl FnMut(usize, Option<usize>, std::ops::Range<usize>, usize),
) {
    let (side, out, k) = (conv.side, conv.out_side(), conv.kernel);
    let positions = out * out;
    let columns = count * positions;
    for c in 0..conv.input {
        for ky in 0..k {
            for kx in 0..k {
                let taps = valid_taps(conv, kx);
                // `valid_taps` makes taps.start * STRIDE + kx >= pad where taps is not empty.
                let first = (taps.start * STRIDE + kx).saturating_sub(conv.pad);
                let row = ((c * k + ky) * k + kx) * columns;
                for b in 0..count {
                    let plane = (c * count + b) * side * side;
                    for oy in 0..out {
                        let iy = (oy * STRIDE + ky) as isize - conv.pad as isize;
                        let input = (0..side as isize)
                            .contains(&iy)
                            .then(|| plane + iy as usize * side);
                        f(row + b * positions + oy * out, input, taps.clone(), first);
                    }
                }
            }
        }
    }
}

/// The chunk's im2col matrix; padding taps read zero. Every element is written, so `cols`
/// needs no clearing.
fn im2col(conv: &Conv, count: usize, x: &[f32], cols: &mut Vec<f32>) {
    let out = conv.out_side();
    cols.resize(conv.patch() * count * out * out, 0.0);
    let side = conv.side;
    for_each_row(conv, count, |col, input, taps, first| {
        let dst = &mut cols[col..col + out];
        let Some(input) = input.filter(|_| !taps.is_empty()) else {
            dst.fill(0.0);
            return;
        };
        let src = &x[input + first..input + side];
        dst[..taps.start].fill(0.0);
        dst[taps.end..].fill(0.0);
        for (d, s) in dst[taps].iter_mut().zip(src.iter().step_by(STRIDE)) {
            *d = *s;
        }
    });
}

/// The adjoint of `im2col`: every tap's gradient added into the input position it read.
fn col2im(conv: &Conv, count: usize, dcols: &[f32], dx: &mut Vec<f32>) {
    dx.clear();
    dx.resize(conv.input * count * conv.side * conv.side, 0.0);
    let side = conv.side;
    for_each_row(conv, count, |col, input, taps, first| {
        let Some(input) = input.filter(|_| !taps.is_empty()) else {
            return;
        };
        let src = &dcols[col + taps.start..col + taps.end];
        let dst = &mut dx[input + first..input + side];
        for (d, s) in dst.iter_mut().step_by(STRIDE).zip(src) {
            *d += s;
        }
    });
}

/// `y[out][sample][pos] = relu(W cols + b)` over the chunk; `cols` holds the im2col matrix.
fn conv_forward(
    conv: &Conv,
    params: &[f32],
    count: usize,
    x: &[f32],
    cols: &mut Vec<f32>,
    y: &mut Vec<f32>,
) {
    im2col(conv, count, x, cols);
    let columns = count * conv.out_side() * conv.out_side();
    let patch = conv.patch();
    y.clear();
    for o in 0..conv.output {
        y.resize((o + 1) * columns, params[conv.bias + o]);
    }
    let w = &params[conv.weight..conv.weight + conv.output * patch];
    gemm(
        conv.output,
        patch,
        columns,
        w,
        (patch as isize, 1),
        cols,
        (columns as isize, 1),
        y,
        true,
    );
    relu(y);
}

/// `y[sample][out] = x[sample][in] W^T + b` over the chunk.
fn dense_forward(layer: &Dense, params: &[f32], count: usize, x: &[f32], y: &mut Vec<f32>) {
    let bias = &params[layer.bias..layer.bias + layer.output];
    y.clear();
    for _ in 0..count {
        y.extend_from_slice(bias);
    }
    let w = &params[layer.weight..layer.weight + layer.input * layer.output];
    gemm(
        count,
        layer.input,
        layer.output,
        x,
        (layer.input as isize, 1),
        w,
        (1, layer.input as isize),
        y,
        true,
    );
}

fn relu(v: &mut [f32]) {
    for x in v {
        *x = x.max(0.0);
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The buffers of one chunk's forward and backward passes, reused from chunk to chunk (every
/// value read is written first in the same pass, so what a previous chunk left in them
/// never reaches a result).
#[derive(Debug, Default)]
pub struct Workspace {
    count: usize,
    /// The images, `[channel][sample][y][x]`.
    input: Vec<f32>,
    /// The im2col matrix of the convolution being run.
    cols: Vec<f32>,
    /// Each convolution's output after its ReLU, `[channel][sample][y][x]`.
    conv_out: Vec<Vec<f32>>,
    /// The last feature map flattened per sample, `[sample][channel * y * x]`.
    features: Vec<f32>,
    /// `[sample][TRUNK_FEATURES]` after the ReLU.
    trunk_out: Vec<f32>,
    /// Per head: `[sample][HEAD_HIDDEN]` after the ReLU, and `[sample][width]`.
    head_hidden: Vec<Vec<f32>>,
    head_out: Vec<Vec<f32>>,
    // Gradients of the backward pass.
    d_hidden: Vec<f32>,
    d_from_head: Vec<f32>,
    d_trunk: Vec<f32>,
    d_features: Vec<f32>,
    d_map: Vec<f32>,
    scratch: Transposed,
}

impl Workspace {
    /// Sample `b`'s outputs, head by head.
    fn outputs(&self, layout: &Layout, b: usize) -> Outputs {
        layout
            .heads
            .iter()
            .zip(&self.head_out)
            .map(|((head, _, _), y)| y[b * head.width()..(b + 1) * head.width()].to_vec())
            .collect()
    }
}

/// The outputs of one sample, head by head in the layout's order (gripper after its sigmoid).
pub type Outputs = Vec<Vec<f32>>;

/// The forward pass over a chunk of `images` (each a normalised `[3, side, side]`, one after
/// the other), keeping in `ws` what the backward pass needs.
fn forward_chunk(layout: &Layout, params: &[f32], images: &[f32], ws: &mut Workspace) {
    let plane = layout.side * layout.side;
    let count = images.len() / (3 * plane);
    ws.count = count;
    // [sample][channel][pixel] -> [channel][sample][pixel]
    ws.input.clear();
    ws.input.resize(images.len(), 0.0);
    for (b, image) in images.chunks_exact(3 * plane).enumerate() {
        for (c, channel) in image.chunks_exact(plane).enumerate() {
            let at = (c * count + b) * plane;
            ws.input[at..at + plane].copy_from_slice(channel);
        }
    }
    let layers = layout.convs.len();
    ws.conv_out.resize_with(layers, Vec::new);
    for (i, conv) in layout.convs.iter().enumerate() {
        let (done, rest) = ws.conv_out.split_at_mut(i);
        let x = if i == 0 { &ws.input } else { &done[i - 1] };
        conv_forward(conv, params, count, x, &mut ws.cols, &mut rest[0]);
    }
    // [channel][sample][pos] -> [sample][channel * pos]
    let last = &layout.convs[layers - 1];
    let positions = last.out_side() * last.out_side();
    let map = &ws.conv_out[layers - 1];
    ws.features.clear();
    for b in 0..count {
        for c in 0..last.output {
            let at = (c * count + b) * positions;
            ws.features.extend_from_slice(&map[at..at + positions]);
        }
    }
    dense_forward(
        &layout.trunk,
        params,
        count,
        &ws.features,
        &mut ws.trunk_out,
    );
    relu(&mut ws.trunk_out);
    ws.head_hidden.resize_with(layout.heads.len(), Vec::new);
    ws.head_out.resize_with(layout.heads.len(), Vec::new);
    for (i, (head, hidden, out)) in layout.heads.iter().enumerate() {
        let h = &mut ws.head_hidden[i];
        dense_forward(hidden, params, count, &ws.trunk_out, h);
        relu(h);
        let y = &mut ws.head_out[i];
        dense_forward(out, params, count, h, y);
        if *head == Head::Gripper {
            y.iter_mut().for_each(|v| *v = sigmoid(*v));
        }
    }
}

/// The network's outputs for one normalised `[3, side, side]` image.
pub fn forward(layout: &Layout, params: &[f32], image: &[f32]) -> Outputs {
    let mut ws = Workspace::default();
    forward_chunk(layout, params, image, &mut ws);
    ws.outputs(layout, 0)
}

fn relu_backward(d: &mut [f32], activated: &[f32]) {
    for (g, a) in d.iter_mut().zip(activated) {
        if *a <= 0.0 {
            *g = 0.0;
        }
    }
}

/// Accumulates the layer's weight and bias gradients over the chunk (`x: [sample][in]`,
/// `dy: [sample][out]`); writes the input's gradient `[sample][in]` into `dx` when given.
fn dense_backward(
    layer: &Dense,
    params: &[f32],
    count: usize,
    x: &[f32],
    dy: &[f32],
    grad: &mut [f32],
    dx: Option<&mut Vec<f32>>,
) {
    let (n_in, n_out) = (layer.input, layer.output);
    let gw = &mut grad[layer.weight..layer.weight + n_in * n_out];
    // dW[out, in] += dy^T[out, sample] x[sample, in]
    gemm(
        n_out,
        count,
        n_in,
        dy,
        (1, n_out as isize),
        x,
        (n_in as isize, 1),
        gw,
        true,
    );
    let gb = &mut grad[layer.bias..layer.bias + n_out];
    for row in dy.chunks_exact(n_out) {
        gb.iter_mut().zip(row).for_each(|(g, d)| *g += d);
    }
    if let Some(dx) = dx {
        let w = &params[layer.weight..layer.weight + n_in * n_out];
        dx.clear();
        dx.resize(count * n_in, 0.0);
        // dx[sample, in] = dy[sample, out] W[out, in]
        gemm(
            count,
            n_out,
            n_in,
            dy,
            (n_out as isize, 1),
            w,
            (n_in as isize, 1),
            dx,
            false,
        );
    }
}

/// Accumulates the convolution's weight and bias gradients over the chunk (`dy` the output's
/// gradient, `[channel][sample][pos]`); writes the input's gradient into `dx` when given.
#[expect(
    clippy::too_many_arguments,
    reason = "the layer, its chunk's buffers and the gradient, passed once per layer"
)]
fn conv_backward(
    conv: &Conv,
    params: &[f32],
    count: usize,
    x: &[f32],
    dy: &[f32],
    grad: &mut [f32],
    scratch: &mut Transposed,
    dx: Option<&mut Vec<f32>>,
) {
    let columns = count * conv.out_side() * conv.out_side();
    let patch = conv.patch();
    // dW[out, patch] = dy[out, col] cols^T[col, patch]: the sum over the chunk's samples
    // and positions in one product. matrixmultiply copies its operands into panels, quickly
    // only along a unit stride (`m` of A, `n` of B) and for whole panels of 16; so both go
    // in column-major, `dy^T[col][out]` and `cols^T[col][patch]` with the patch padded to a
    // multiple of 16 (the padding's zeros give the padded columns of `t.dw`, dropped).
    let t = &mut *scratch;
    let padded = patch.next_multiple_of(16);
    transpose(dy, conv.output, columns, conv.output, &mut t.dy);
    im2row(conv, count, x, padded, &mut t.cols);
    t.dw.clear();
    t.dw.resize(conv.output * padded, 0.0);
    gemm(
        conv.output,
        columns,
        padded,
        &t.dy,
        (1, conv.output as isize),
        &t.cols,
        (padded as isize, 1),
        &mut t.dw,
        false,
    );
    let gw = &mut grad[conv.weight..conv.weight + conv.output * patch];
    for (g, d) in gw.chunks_exact_mut(patch).zip(t.dw.chunks_exact(padded)) {
        g.iter_mut().zip(d).for_each(|(g, d)| *g += d);
    }
    for (g, row) in grad[conv.bias..conv.bias + conv.output]
        .iter_mut()
        .zip(dy.chunks_exact(columns))
    {
        *g += row.iter().sum::<f32>();
    }
    let Some(dx) = dx else { return };
    let w = &params[conv.weight..conv.weight + conv.output * patch];
    let d_cols = &mut scratch.d_cols;
    d_cols.clear();
    d_cols.resize(patch * columns, 0.0);
    // dcols[patch, col] = W^T[patch, out] dy[out, col]
    gemm(
        patch,
        conv.output,
        columns,
        w,
        (1, patch as isize),
        dy,
        (columns as isize, 1),
        d_cols,
        false,
    );
    col2im(conv, count, d_cols, dx);
}

/// `dst[c * stride + r] = src[r * cols + c]` for `src: [rows][cols]`; `dst` is `[cols][stride]`
/// with `stride >= rows`, the columns past `rows` zero.
fn transpose(src: &[f32], rows: usize, cols: usize, stride: usize, dst: &mut Vec<f32>) {
    dst.clear();
    dst.resize(cols * stride, 0.0);
    for (r, row) in src.chunks_exact(cols).take(rows).enumerate() {
        for (c, v) in row.iter().enumerate() {
            dst[c * stride + r] = *v;
        }
    }
}

/// The chunk's im2col matrix transposed, `[sample][oy][ox][patch]`, each row padded with
/// zeros to `stride`: read from the input directly (a transpose of `im2col`'s matrix reads
/// rows thousands of floats apart, which collide in the cache).
fn im2row(conv: &Conv, count: usize, x: &[f32], stride: usize, rows: &mut Vec<f32>) {
    let (side, out, k, pad) = (conv.side, conv.out_side(), conv.kernel, conv.pad);
    let patch = conv.patch();
    // Every element is written below (padding taps and columns as zeros): no clearing.
    rows.resize(count * out * out * stride, 0.0);
    for (j, row) in rows.chunks_exact_mut(stride).enumerate() {
        let (b, oy, ox) = (j / (out * out), j / out % out, j % out);
        let (taps, padding) = row.split_at_mut(patch);
        padding.fill(0.0);
        for (c, channel) in taps.chunks_exact_mut(k * k).enumerate() {
            let plane = (c * count + b) * side * side;
            for (ky, line_taps) in channel.chunks_exact_mut(k).enumerate() {
                let iy = (oy * STRIDE + ky) as isize - pad as isize;
                if iy < 0 || iy >= side as isize {
                    line_taps.fill(0.0);
                    continue;
                }
                let line = &x[plane + iy as usize * side..plane + (iy as usize + 1) * side];
                for (kx, t) in line_taps.iter_mut().enumerate() {
                    let ix = (ox * STRIDE + kx) as isize - pad as isize;
                    *t = if ix >= 0 && ix < side as isize {
                        line[ix as usize]
                    } else {
                        0.0
                    };
                }
            }
        }
    }
}

/// The backward pass's copies of a convolution's operands in the layouts its GEMMs read fast.
#[derive(Debug, Default)]
struct Transposed {
    dy: Vec<f32>,
    cols: Vec<f32>,
    dw: Vec<f32>,
    d_cols: Vec<f32>,
}

/// `grad += d loss / d params` for the chunk `forward_chunk` left in `ws`, where `d_outputs`
/// holds the loss's gradient per head, `[sample][width]` (after the gripper's sigmoid).
fn backward_chunk(
    layout: &Layout,
    params: &[f32],
    d_outputs: &mut [Vec<f32>],
    ws: &mut Workspace,
    grad: &mut [f32],
) {
    let count = ws.count;
    for (i, (head, hidden, out)) in layout.heads.iter().enumerate() {
        let dy = &mut d_outputs[i];
        if *head == Head::Gripper {
            for (d, p) in dy.iter_mut().zip(&ws.head_out[i]) {
                *d *= p * (1.0 - p);
            }
        }
        let h = &ws.head_hidden[i];
        dense_backward(out, params, count, h, dy, grad, Some(&mut ws.d_hidden));
        relu_backward(&mut ws.d_hidden, h);
        let target = if i == 0 {
            &mut ws.d_trunk
        } else {
            &mut ws.d_from_head
        };
        dense_backward(
            hidden,
            params,
            count,
            &ws.trunk_out,
            &ws.d_hidden,
            grad,
            Some(target),
        );
        if i > 0 {
            ws.d_trunk
                .iter_mut()
                .zip(&ws.d_from_head)
                .for_each(|(a, b)| *a += b);
        }
    }
    relu_backward(&mut ws.d_trunk, &ws.trunk_out);
    dense_backward(
        &layout.trunk,
        params,
        count,
        &ws.features,
        &ws.d_trunk,
        grad,
        Some(&mut ws.d_features),
    );
    // [sample][channel * pos] -> [channel][sample][pos]
    let layers = layout.convs.len();
    let last = &layout.convs[layers - 1];
    let positions = last.out_side() * last.out_side();
    ws.d_map.clear();
    ws.d_map.resize(ws.d_features.len(), 0.0);
    for (b, sample) in ws
        .d_features
        .chunks_exact(last.output * positions)
        .enumerate()
    {
        for (c, channel) in sample.chunks_exact(positions).enumerate() {
            let at = (c * count + b) * positions;
            ws.d_map[at..at + positions].copy_from_slice(channel);
        }
    }
    for (i, conv) in layout.convs.iter().enumerate().rev() {
        relu_backward(&mut ws.d_map, &ws.conv_out[i]);
        let dy = std::mem::take(&mut ws.d_map);
        // The input's gradient goes into the features' buffer, free since the trunk's pass.
        let dx = (i > 0).then_some(&mut ws.d_features);
        let x = if i == 0 {
            &ws.input
        } else {
            &ws.conv_out[i - 1]
        };
        conv_backward(conv, params, count, x, &dy, grad, &mut ws.scratch, dx);
        ws.d_map = dy;
        std::mem::swap(&mut ws.d_map, &mut ws.d_features);
    }
}

/// One sample's labels, head by head in the layout's order.
pub type Targets = Vec<Vec<f32>>;

/// The L1 loss of one sample's outputs (sum over heads of the mean absolute error over the
/// head's components) and its gradient, scaled by `1 / batch` so the batch's loss is a mean,
/// appended head by head to `grads`.
fn l1(outputs: &Outputs, targets: &Targets, batch: usize, grads: &mut [Vec<f32>]) -> f64 {
    let mut loss = 0.0f64;
    for ((y, t), g) in outputs.iter().zip(targets).zip(grads) {
        let n = y.len() as f32;
        for (a, b) in y.iter().zip(t) {
            let d = a - b;
            loss += f64::from(d.abs() / n);
            // The subgradient at 0 is 0.
            g.push(d.signum() * f32::from(d != 0.0) / (n * batch as f32));
        }
    }
    loss
}

/// The summed loss of a chunk of samples (`images` one after the other, `targets` one per
/// image), its gradient added into `grad`, each sample's share scaled by `1 / batch`. One
/// pass over the chunk: each layer is one GEMM over all its samples, so the result depends
/// on which samples share the chunk (the order the sums run in) and on nothing else.
pub fn chunk_gradient(
    layout: &Layout,
    params: &[f32],
    images: &[f32],
    targets: &[Targets],
    batch: usize,
    ws: &mut Workspace,
    grad: &mut [f32],
) -> f64 {
    forward_chunk(layout, params, images, ws);
    let mut d_outputs = vec![Vec::new(); layout.heads.len()];
    let mut loss = 0.0;
    for (b, t) in targets.iter().enumerate() {
        loss += l1(&ws.outputs(layout, b), t, batch, &mut d_outputs);
    }
    backward_chunk(layout, params, &mut d_outputs, ws, grad);
    loss
}

/// The summed loss of a chunk of samples without its gradient.
pub fn chunk_loss(
    layout: &Layout,
    params: &[f32],
    images: &[f32],
    targets: &[Targets],
    ws: &mut Workspace,
) -> f64 {
    forward_chunk(layout, params, images, ws);
    let mut unused = vec![Vec::new(); layout.heads.len()];
    targets
        .iter()
        .enumerate()
        .map(|(b, t)| l1(&ws.outputs(layout, b), t, 1, &mut unused))
        .sum()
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

    /// A chunk of `count` samples: the images one after the other, the labels.
    fn chunk(layout: &Layout, count: usize, seed: u64) -> (Vec<f32>, Vec<Targets>) {
        let mut images = Vec::new();
        let mut targets = Vec::new();
        for b in 0..count {
            let (image, t) = sample(layout, seed + b as u64);
            images.extend(image);
            targets.push(t);
        }
        (images, targets)
    }

    fn all_heads() -> Heads {
        Heads {
            rotation: true,
            gripper: true,
        }
    }

    /// Every parameter tensor's analytic gradient over a chunk of three samples against
    /// central differences of the chunk's mean loss in f64 terms: the backward pass is the
    /// forward pass's derivative, samples kept apart where the layers interleave them.
    #[test]
    fn gradients_match_finite_differences() {
        let layout = Layout::new(16, all_heads());
        let params = layout.init(3);
        let (images, targets) = chunk(&layout, 3, 9);
        let mut ws = Workspace::default();
        let mut grad = vec![0.0f32; layout.parameters];
        chunk_gradient(&layout, &params, &images, &targets, 3, &mut ws, &mut grad);
        let mut loss = |p: &[f32]| chunk_loss(&layout, p, &images, &targets, &mut ws) / 3.0;
        // A few parameters of every tensor.
        let mut probes = Vec::new();
        for c in &layout.convs {
            probes.extend([c.weight, c.weight + 7, c.bias]);
        }
        probes.extend([layout.trunk.weight + 3, layout.trunk.bias + 1]);
        for (_, hidden, out) in &layout.heads {
            probes.extend([hidden.weight + 5, hidden.bias, out.weight + 1, out.bias]);
        }
        let base = loss(&params);
        let mut checked = 0;
        for &p in &probes {
            let eps = 1e-3f32;
            let mut plus = params.clone();
            plus[p] += eps;
            let mut minus = params.clone();
            minus[p] -= eps;
            let (up, down) = (loss(&plus), loss(&minus));
            let numeric = (up - down) / (2.0 * f64::from(eps));
            let analytic = f64::from(grad[p]);
            // L1 and ReLU kinks make a difference quotient wrong where one is crossed; skip
            // the (rare) probes whose two one-sided slopes disagree.
            let right = (up - base) / f64::from(eps);
            let left = (base - down) / f64::from(eps);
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

    /// A chunk's outputs and gradient are its samples' own, each computed alone, up to the
    /// order the sums run in: no sample leaks into another's place in the interleaved
    /// buffers, at an input size whose last feature map is not square-one.
    #[test]
    fn a_chunk_is_the_sum_of_its_samples() {
        let layout = Layout::new(40, all_heads());
        let params = layout.init(5);
        let count = 5;
        let (images, targets) = chunk(&layout, count, 21);
        let mut ws = Workspace::default();
        let mut together = vec![0.0f32; layout.parameters];
        let loss = chunk_gradient(
            &layout,
            &params,
            &images,
            &targets,
            4,
            &mut ws,
            &mut together,
        );
        let mut alone = vec![0.0f32; layout.parameters];
        let mut alone_loss = 0.0;
        let size = images.len() / count;
        for (b, (image, t)) in images.chunks_exact(size).zip(&targets).enumerate() {
            let outputs = forward(&layout, &params, image);
            forward_chunk(&layout, &params, &images, &mut ws);
            for (x, y) in outputs
                .iter()
                .flatten()
                .zip(ws.outputs(&layout, b).iter().flatten())
            {
                assert!(
                    (x - y).abs() <= 1e-5,
                    "sample {b}: alone {x}, in the chunk {y}"
                );
            }
            alone_loss += chunk_gradient(
                &layout,
                &params,
                image,
                std::slice::from_ref(t),
                4,
                &mut Workspace::default(),
                &mut alone,
            );
        }
        assert!(
            (loss - alone_loss).abs() <= 1e-5 * alone_loss,
            "{loss} vs {alone_loss}"
        );
        let scale = alone.iter().fold(0.0f32, |m, g| m.max(g.abs()));
        assert!(scale > 0.0);
        for (i, (a, b)) in together.iter().zip(&alone).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * scale,
                "parameter {i}: chunk {a}, samples alone {b} (largest {scale})"
            );
        }
    }

    /// A workspace reused after a larger chunk gives the bytes a fresh one gives: nothing a
    /// previous chunk left behind is read.
    #[test]
    fn a_reused_workspace_changes_nothing() {
        let layout = Layout::new(24, all_heads());
        let params = layout.init(8);
        let (big, big_targets) = chunk(&layout, 6, 40);
        let (small, small_targets) = chunk(&layout, 2, 70);
        let run = |ws: &mut Workspace| {
            let mut grad = vec![0.0f32; layout.parameters];
            let loss = chunk_gradient(&layout, &params, &small, &small_targets, 2, ws, &mut grad);
            (
                loss.to_bits(),
                grad.iter().map(|g| g.to_bits()).collect::<Vec<_>>(),
            )
        };
        let mut reused = Workspace::default();
        let mut scratch = vec![0.0f32; layout.parameters];
        chunk_gradient(
            &layout,
            &params,
            &big,
            &big_targets,
            6,
            &mut reused,
            &mut scratch,
        );
        assert!(run(&mut reused) == run(&mut Workspace::default()));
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
