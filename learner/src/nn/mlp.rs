//! An MLP that trains without libtorch: parameters and gradients in one flat buffer each (the shared
//! layout of `prc_common::nets`, so the parameters are the vector actors receive and files hold), a
//! forward pass that keeps each layer's output on a [`Tape`], and a backward pass that accumulates
//! parameter gradients and, when asked, the gradient with respect to the input. Every buffer is sized
//! once; a step allocates nothing.

use prc_common::nets::{Hidden, MlpSpec, Output};

use super::gemm::{Init, Strided, gemm};

#[derive(Clone, Copy, Debug)]
struct Layer {
    n_in: usize,
    n_out: usize,
    /// Offset of the weight (n_out × n_in, row-major) in the flat buffers; the bias follows it.
    w: usize,
    /// Offset of this layer's transposed weight (n_in × n_out) in `wt`.
    wt: usize,
}

impl Layer {
    fn b(&self) -> usize {
        self.w + self.n_in * self.n_out
    }
}

pub struct Mlp {
    spec: MlpSpec,
    layers: Vec<Layer>,
    params: Vec<f32>,
    grads: Vec<f32>,
    /// Each layer's weight transposed, for the forward product: derived from `params` by `sync`.
    wt: Vec<f32>,
}

/// One forward pass's activations (what backward needs), for batches up to the capacity it was made for.
pub struct Tape {
    capacity: usize,
    batch: usize,
    /// Per layer: its output after the activation, batch × n_out.
    outputs: Vec<Vec<f32>>,
    /// Backward scratch: the gradient flowing into a layer's output, and the one it passes down.
    grad_out: Vec<f32>,
    grad_in: Vec<f32>,
}

/// What a backward pass does with the parameter gradients.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamGrads {
    /// Leaves them (only the input gradient is wanted).
    Skip,
    /// Overwrites [`Mlp::grads`] with this pass's.
    Overwrite,
    /// Adds this pass's to [`Mlp::grads`].
    Accumulate,
}

impl Tape {
    /// The last forward pass's output (batch × output).
    pub fn output(&self) -> &[f32] {
        let last = self.outputs.last().expect("an MLP has a layer");
        &last[..self.batch * (last.len() / self.capacity)]
    }

    pub fn batch(&self) -> usize {
        self.batch
    }
}

/// `dst` (cols × rows) = `src` (rows × cols)ᵀ, in 8 × 8 tiles so that both sides move a cache line at
/// a time.
fn transpose(src: &[f32], rows: usize, cols: usize, dst: &mut [f32]) {
    assert!(src.len() == rows * cols && dst.len() == rows * cols);
    const T: usize = 8;
    for r0 in (0..rows).step_by(T) {
        for c0 in (0..cols).step_by(T) {
            for r in r0..(r0 + T).min(rows) {
                for c in c0..(c0 + T).min(cols) {
                    // SAFETY: r < rows and c < cols, and both slices hold rows × cols values.
                    unsafe {
                        *dst.get_unchecked_mut(c * rows + r) = *src.get_unchecked(r * cols + c)
                    };
                }
            }
        }
    }
}

fn split<'a>(layers: &[Layer], mut buf: &'a mut [f32]) -> Vec<(Vec<usize>, &'a mut [f32])> {
    let mut out = vec![];
    for l in layers {
        let (w, rest) = buf.split_at_mut(l.n_in * l.n_out);
        let (b, rest) = rest.split_at_mut(l.n_out);
        out.push((vec![l.n_out, l.n_in], w));
        out.push((vec![l.n_out], b));
        buf = rest;
    }
    out
}

impl Mlp {
    /// Zero parameters; set them with [`Mlp::load_flat`].
    pub fn new(spec: &MlpSpec) -> Mlp {
        let mut layers = vec![];
        let (mut w, mut wt) = (0, 0);
        for (n_in, n_out) in spec.layers() {
            layers.push(Layer { n_in, n_out, w, wt });
            w += n_in * n_out + n_out;
            wt += n_in * n_out;
        }
        Mlp {
            spec: spec.clone(),
            layers,
            params: vec![0.0; w],
            grads: vec![0.0; w],
            wt: vec![0.0; wt],
        }
    }

    pub fn spec(&self) -> &MlpSpec {
        &self.spec
    }

    pub fn num_params(&self) -> usize {
        self.params.len()
    }

    /// The parameters in the shared flat layout.
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    pub fn grads(&self) -> &[f32] {
        &self.grads
    }

    /// Replaces the parameters; `flat` must hold exactly `num_params` values.
    pub fn load_flat(&mut self, flat: &[f32]) {
        self.params.copy_from_slice(flat);
        self.sync();
    }

    /// Changes the parameters through `f` (an optimiser step, a Polyak average), then refreshes what is
    /// derived from them.
    pub fn update_params(&mut self, f: impl FnOnce(&mut [f32], &[f32])) {
        f(&mut self.params, &self.grads);
        self.sync();
    }

    /// θ ← θ + τ (θ_src − θ), as `Tensor::lerp_` computes it. Element-wise, so the transposed weights
    /// are averaged the same way rather than transposed again.
    pub fn polyak_from(&mut self, src: &Mlp, tau: f32) {
        assert_eq!(
            self.params.len(),
            src.params.len(),
            "Polyak between MLPs of one shape"
        );
        for (dst, src) in [(&mut self.params, &src.params), (&mut self.wt, &src.wt)] {
            for (t, &s) in dst.iter_mut().zip(src.iter()) {
                *t += tau * (s - *t);
            }
        }
    }

    pub fn zero_grads(&mut self) {
        self.grads.fill(0.0);
    }

    /// Mutable views of each tensor (weight, bias per layer) of `buf`, a buffer in the flat layout: how
    /// checkpoints name and fill the parameters and the optimiser's moments.
    pub fn split_tensors<'a>(&self, buf: &'a mut [f32]) -> Vec<(Vec<usize>, &'a mut [f32])> {
        split(&self.layers, buf)
    }

    /// The parameters' tensors, as [`Mlp::split_tensors`]; call [`Mlp::sync`] after writing them.
    pub fn param_tensors_mut(&mut self) -> Vec<(Vec<usize>, &mut [f32])> {
        split(&self.layers, &mut self.params)
    }

    /// Refreshes the transposed weights from the parameters.
    pub fn sync(&mut self) {
        for l in &self.layers {
            let w = &self.params[l.w..l.w + l.n_in * l.n_out];
            let wt = &mut self.wt[l.wt..l.wt + l.n_in * l.n_out];
            transpose(w, l.n_out, l.n_in, wt);
        }
    }

    pub fn tape(&self, capacity: usize) -> Tape {
        let widest = self
            .layers
            .iter()
            .map(|l| l.n_in.max(l.n_out))
            .max()
            .unwrap_or(0);
        Tape {
            capacity,
            batch: 0,
            outputs: self
                .layers
                .iter()
                .map(|l| vec![0.0; capacity * l.n_out])
                .collect(),
            grad_out: vec![0.0; capacity * widest],
            grad_in: vec![0.0; capacity * widest],
        }
    }

    /// Runs `input` (batch × spec.input, row-major) through the network; returns batch × spec.output.
    pub fn forward<'t>(&self, input: &[f32], batch: usize, tape: &'t mut Tape) -> &'t [f32] {
        assert!(
            batch <= tape.capacity,
            "batch {batch} > tape capacity {}",
            tape.capacity
        );
        assert_eq!(input.len(), batch * self.spec.input, "input length");
        tape.batch = batch;
        let last = self.layers.len() - 1;
        for (idx, l) in self.layers.iter().enumerate() {
            let (done, rest) = tape.outputs.split_at_mut(idx);
            let x: &[f32] = if idx == 0 {
                input
            } else {
                &done[idx - 1][..batch * l.n_in]
            };
            let y = &mut rest[0][..batch * l.n_out];
            gemm(
                batch,
                l.n_out,
                l.n_in,
                Strided::rows(x, l.n_in),
                &self.wt[l.wt..l.wt + l.n_in * l.n_out],
                l.n_out,
                y,
                l.n_out,
                Init::Bias(&self.params[l.b()..l.b() + l.n_out]),
            );
            if idx < last {
                match self.spec.hidden_activation {
                    Hidden::Relu => y.iter_mut().for_each(|v| *v = v.max(0.0)),
                    Hidden::Tanh => super::math::tanh_in_place(y),
                }
            } else if self.spec.output_activation == Output::Tanh {
                super::math::tanh_in_place(y);
            }
        }
        tape.output()
    }

    /// Backpropagates `grad_output` (dL/d output, batch × spec.output) through the pass on `tape`, whose
    /// input was `input`. `param_grads` says what happens to [`Mlp::grads`]; with `grad_input`,
    /// dL/d input (batch × spec.input) is written there.
    pub fn backward(
        &mut self,
        input: &[f32],
        tape: &mut Tape,
        grad_output: &[f32],
        param_grads: ParamGrads,
        mut grad_input: Option<&mut [f32]>,
    ) {
        let batch = tape.batch;
        assert_eq!(
            grad_output.len(),
            batch * self.spec.output,
            "gradient length"
        );
        assert_eq!(input.len(), batch * self.spec.input, "input length");
        // g: dL/d(pre-activation) of the current layer, in tape.grad_out.
        self.through_output(tape, grad_output);
        for idx in (0..self.layers.len()).rev() {
            let l = self.layers[idx];
            let x: &[f32] = if idx == 0 {
                input
            } else {
                &tape.outputs[idx - 1][..batch * l.n_in]
            };
            let g = &tape.grad_out[..batch * l.n_out];
            if param_grads != ParamGrads::Skip {
                self.layer_param_grads(l, g, x, batch, param_grads);
            }
            if idx == 0 && grad_input.is_none() {
                break;
            }
            // dL/dx (batch × n_in) = g · W.
            let dx: &mut [f32] = if idx == 0 {
                grad_input.as_deref_mut().expect("checked above")
            } else {
                &mut tape.grad_in[..batch * l.n_in]
            };
            assert_eq!(dx.len(), batch * l.n_in, "input gradient length");
            gemm(
                batch,
                l.n_in,
                l.n_out,
                Strided::rows(g, l.n_out),
                &self.params[l.w..l.w + l.n_in * l.n_out],
                l.n_in,
                dx,
                l.n_in,
                Init::Zero,
            );
            if idx > 0 {
                // Through the hidden activation of the layer below (its output is x).
                through_hidden(
                    self.spec.hidden_activation,
                    &mut tape.grad_in[..batch * l.n_in],
                    x,
                );
                std::mem::swap(&mut tape.grad_out, &mut tape.grad_in);
            }
        }
    }

    /// dL/d(pre-activation) of the last layer into `tape.grad_out`, from dL/d output.
    fn through_output(&self, tape: &mut Tape, grad_output: &[f32]) {
        let n = tape.batch * self.spec.output;
        let out = &tape.outputs[self.layers.len() - 1][..n];
        let g = &mut tape.grad_out[..n];
        match self.spec.output_activation {
            Output::Linear => g.copy_from_slice(grad_output),
            Output::Tanh => {
                for ((g, &d), &y) in g.iter_mut().zip(grad_output).zip(out) {
                    *g = d * (1.0 - y * y);
                }
            }
        }
    }

    /// Layer `l`'s parameter gradients from its pre-activation gradient `g` and input `x`:
    /// dW (n_out × n_in) (+)= gᵀ · x; db (+)= Σ_rows g.
    fn layer_param_grads(
        &mut self,
        l: Layer,
        g: &[f32],
        x: &[f32],
        batch: usize,
        param_grads: ParamGrads,
    ) {
        let (dw, db) = self.grads[l.w..l.b() + l.n_out].split_at_mut(l.n_in * l.n_out);
        let init = if param_grads == ParamGrads::Overwrite {
            db.fill(0.0);
            Init::Zero
        } else {
            Init::Accumulate
        };
        gemm(
            l.n_out,
            l.n_in,
            batch,
            Strided::transposed(g, l.n_out),
            x,
            l.n_in,
            dw,
            l.n_in,
            init,
        );
        for row in g.chunks_exact(l.n_out) {
            for (d, &v) in db.iter_mut().zip(row) {
                *d += v;
            }
        }
    }
}

/// dL/dx of a hidden activation's input, in place, from dL/dh and the activation's output h.
fn through_hidden(act: Hidden, dx: &mut [f32], h: &[f32]) {
    match act {
        Hidden::Relu => {
            for (d, &h) in dx.iter_mut().zip(h) {
                *d = if h > 0.0 { *d } else { 0.0 };
            }
        }
        Hidden::Tanh => {
            for (d, &h) in dx.iter_mut().zip(h) {
                *d *= 1.0 - h * h;
            }
        }
    }
}

#[cfg(all(test, feature = "reference"))]
pub(crate) mod tests {
    use super::*;
    use prc_common::nets::torch::TchMlp;
    use tch::{Device, Kind, Tensor, nn};

    /// Forward values, parameter gradients and input gradients against libtorch's autograd, for both
    /// hidden activations and both output activations.
    #[test]
    fn forward_and_backward_match_libtorch() {
        let _rng = crate::torch_rng_lock();
        for (hidden, output) in [
            (Hidden::Relu, Output::Linear),
            (Hidden::Tanh, Output::Tanh),
            (Hidden::Relu, Output::Tanh),
        ] {
            tch::manual_seed(5);
            let spec = MlpSpec::new(7, &[64, 20], 3, hidden, output);
            let vs = nn::VarStore::new(Device::Cpu);
            let net = TchMlp::new(&vs.root(), &spec);
            let mut mlp = Mlp::new(&spec);
            let mut flat = vec![0f32; spec.num_params()];
            prc_common::nets::torch::write_flat(&net.params(), &mut flat).unwrap();
            mlp.load_flat(&flat);
            let batch = 37;
            let x = Tensor::randn([batch, 7], (Kind::Float, Device::Cpu)).set_requires_grad(true);
            let w = Tensor::randn([batch, 3], (Kind::Float, Device::Cpu));
            let y = net.forward(&x);
            (&y * &w).sum(Kind::Float).backward();

            let xs: Vec<f32> = Vec::try_from(x.detach().flatten(0, 1)).unwrap();
            let ws: Vec<f32> = Vec::try_from(w.flatten(0, 1)).unwrap();
            let mut tape = mlp.tape(64);
            let ours = mlp.forward(&xs, batch as usize, &mut tape).to_vec();
            let theirs: Vec<f32> = Vec::try_from(y.detach().flatten(0, 1)).unwrap();
            close(&ours, &theirs, "output");
            let mut dx = vec![0f32; xs.len()];
            mlp.backward(&xs, &mut tape, &ws, ParamGrads::Overwrite, Some(&mut dx));
            let grads: Vec<Tensor> = net.params().iter().map(|p| p.grad()).collect();
            let mut want = vec![0f32; spec.num_params()];
            prc_common::nets::torch::write_flat(&grads, &mut want).unwrap();
            close(mlp.grads(), &want, "parameter gradients");
            close(
                &dx,
                &Vec::<f32>::try_from(x.grad().flatten(0, 1)).unwrap(),
                "input gradient",
            );
            // A second backward accumulates.
            mlp.forward(&xs, batch as usize, &mut tape);
            mlp.backward(&xs, &mut tape, &ws, ParamGrads::Accumulate, None);
            let twice: Vec<f32> = want.iter().map(|g| 2.0 * g).collect();
            close(mlp.grads(), &twice, "accumulated gradients");
        }
    }

    pub(crate) fn close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                "{what}[{i}]: {x} vs {y}"
            );
        }
    }
}
