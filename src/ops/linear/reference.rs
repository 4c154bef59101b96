//! f64 references of the dense layer on row-major host matrices (the tests' oracle).
/// `y[m, n] = Σ_k x[m, k] w[n, k] + b[n]`.
pub fn forward(x: &[f64], w: &[f64], b: &[f64], rows: usize, inp: usize, out: usize) -> Vec<f64> {
    let mut y = vec![0.0; rows * out];
    for m in 0..rows {
        for n in 0..out {
            let mut s = b[n];
            for k in 0..inp {
                s += x[m * inp + k] * w[n * inp + k];
            }
            y[m * out + n] = s;
        }
    }
    y
}

/// `y = lrelu(x wᵀ + b)`.
pub fn forward_act(
    x: &[f64],
    w: &[f64],
    b: &[f64],
    rows: usize,
    inp: usize,
    out: usize,
    slope: f64,
) -> Vec<f64> {
    crate::ops::activation::cpu::leaky_relu(&forward(x, w, b, rows, inp, out), slope)
}

/// A layer's sizes: `x` `[rows, inp]`, `w` `[out, inp]`.
#[derive(Clone, Copy, Debug)]
pub struct Dims {
    pub rows: usize,
    pub inp: usize,
    pub out: usize,
}

/// `y = lrelu(x wᵀ + b + res)`.
pub fn forward_res_act(x: &[f64], (w, b): (&[f64], &[f64]), res: &[f64], dims: Dims, slope: f64) -> Vec<f64> {
    let Dims { rows, inp, out } = dims;
    let v: Vec<f64> = forward(x, w, b, rows, inp, out).iter().zip(res).map(|(v, r)| v + r).collect();
    crate::ops::activation::cpu::leaky_relu(&v, slope)
}

/// `dx[m, k] = Σ_n dy[m, n] w[n, k]`.
pub fn backward_input(dy: &[f64], w: &[f64], rows: usize, inp: usize, out: usize) -> Vec<f64> {
    let mut dx = vec![0.0; rows * inp];
    for m in 0..rows {
        for n in 0..out {
            let g = dy[m * out + n];
            for k in 0..inp {
                dx[m * inp + k] += g * w[n * inp + k];
            }
        }
    }
    dx
}

/// `(dw[n, k] = Σ_m dy[m, n] x[m, k], db[n] = Σ_m dy[m, n])`.
pub fn backward_weight(dy: &[f64], x: &[f64], rows: usize, inp: usize, out: usize) -> (Vec<f64>, Vec<f64>) {
    let mut dw = vec![0.0; out * inp];
    let mut db = vec![0.0; out];
    for m in 0..rows {
        for n in 0..out {
            let g = dy[m * out + n];
            db[n] += g;
            for k in 0..inp {
                dw[n * inp + k] += g * x[m * inp + k];
            }
        }
    }
    (dw, db)
}
