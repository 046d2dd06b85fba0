//! The backward pass of the vendored candle-core (vendor/README.md) stores a node's first
//! gradient as is, where candle 0.11.1 added it to a fresh zero tensor. These tests pin what
//! that must not change: the sign of a first gradient reached through a subtraction or a
//! division's denominator, the sum when a tensor feeds several nodes, and first gradients that
//! arrive as views (transposed, broadcast, or narrowed with an offset).

use candle_core::{DType, Device, Tensor, Var, D};

fn vec_of(t: &Tensor) -> Vec<f64> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn close(name: &str, got: &[f64], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{name}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() < 1e-12 * (1.0 + w.abs()), "{name}[{i}]: got {g}, want {w}");
    }
}

#[test]
fn first_gradient_through_a_subtraction_or_a_denominator_is_negated() {
    let a = Var::from_vec(vec![1.0f64, 2.0, 3.0], 3, &Device::Cpu).unwrap();
    let b = Var::from_vec(vec![0.5f64, -4.0, 2.0], 3, &Device::Cpu).unwrap();
    // b reaches the loss only as a subtrahend: its first (and only) gradient is −1.
    let g = (a.as_tensor() - b.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
    close("d(a-b)/db", &vec_of(g.get(b.as_tensor()).unwrap()), &[-1.0, -1.0, -1.0]);
    close("d(a-b)/da", &vec_of(g.get(a.as_tensor()).unwrap()), &[1.0, 1.0, 1.0]);
    // ... and only as a denominator: −a / b².
    let g = (a.as_tensor() / b.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
    let want: Vec<f64> = [1.0, 2.0, 3.0].iter().zip([0.5, -4.0, 2.0]).map(|(a, b)| -a / (b * b)).collect();
    close("d(a/b)/db", &vec_of(g.get(b.as_tensor()).unwrap()), &want);
}

#[test]
fn gradients_of_a_tensor_used_several_times_add_up() {
    let x = Var::from_vec(vec![0.3f64, -1.2, 2.0, 0.7], 4, &Device::Cpu).unwrap();
    let t = x.as_tensor();
    // x feeds an add (twice), a mul (both sides), a subtraction (as subtrahend, after a
    // first gradient already arrived) and an affine map: d/dx = 1 + 1 + 2x − 1 + 3.
    let y = ((t + t).unwrap() + t.mul(t).unwrap()).unwrap();
    let y = (y - t).unwrap();
    let y = (y + t.affine(3.0, 1.0).unwrap()).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    let want: Vec<f64> = [0.3, -1.2, 2.0, 0.7].iter().map(|x| 4.0 + 2.0 * x).collect();
    close("d/dx", &vec_of(g.get(t).unwrap()), &want);
}

#[test]
fn first_gradients_that_arrive_as_views_are_stored_contiguous() {
    let dev = Device::Cpu;
    let w = Var::from_vec((0..6).map(|i| i as f64 * 0.5 - 1.0).collect(), (2, 3), &dev).unwrap();
    let bias = Var::from_vec(vec![0.1f64, 0.2, 0.3], 3, &dev).unwrap();
    let tail = Var::from_vec(vec![5.0f64, 6.0], (1, 2), &dev).unwrap();
    let c = Tensor::from_vec((0..6).map(|i| 1.0 + i as f64).collect(), (3, 2), &dev).unwrap();
    // Transposed: w's only gradient is cᵀ arriving through a transpose (a strided view).
    let y1 = w.as_tensor().t().unwrap().mul(&c).unwrap().sum_all().unwrap();
    // Broadcast: bias is added to every row of w; its gradient sums the rows of the weights.
    let m = Tensor::from_vec(vec![1.0f64, -2.0, 3.0, 0.5, 0.25, -1.0], (2, 3), &dev).unwrap();
    let y2 = w.as_tensor().broadcast_add(bias.as_tensor()).unwrap().mul(&m).unwrap().sum_all().unwrap();
    // Narrowed with an offset: `tail` is the second row of a concatenation, so its gradient is
    // a narrow of the concatenation's, starting past the first row.
    let k = Tensor::from_vec(vec![1.0f64, 2.0, 3.0, 4.0], (2, 2), &dev).unwrap();
    let top = Tensor::from_vec(vec![9.0f64, 9.0], (1, 2), &dev).unwrap();
    let y3 = Tensor::cat(&[&top, tail.as_tensor()], 0).unwrap().mul(&k).unwrap().sum_all().unwrap();
    let g = ((y1 + y2).unwrap() + y3).unwrap().backward().unwrap();

    let gw = g.get(w.as_tensor()).unwrap();
    assert!(gw.is_contiguous(), "w's gradient is stored as a view");
    let ct: Vec<f64> = vec_of(&c.t().unwrap().contiguous().unwrap());
    let want: Vec<f64> = ct.iter().zip(vec_of(&m)).map(|(a, b)| a + b).collect();
    close("dy/dw", &vec_of(gw), &want);
    let gb = g.get(bias.as_tensor()).unwrap();
    assert!(gb.is_contiguous());
    close("dy/dbias", &vec_of(gb), &[1.5, -1.75, 2.0]);
    let gt = g.get(tail.as_tensor()).unwrap();
    assert!(gt.is_contiguous());
    close("dy/dtail", &vec_of(gt), &[3.0, 4.0]);
}

#[test]
fn reductions_broadcast_their_first_gradient_back_to_the_input() {
    let dev = Device::Cpu;
    let x = Var::from_vec(vec![1.0f32, 5.0, 2.0, -3.0, 4.0, 0.0], (2, 3), &dev).unwrap();
    // Row maxima (5 and 4) and row sums, each reached once.
    let mx = x.as_tensor().max_keepdim(D::Minus1).unwrap();
    let s = x.as_tensor().sum_keepdim(D::Minus1).unwrap();
    let y = (mx.affine(2.0, 0.0).unwrap() + s).unwrap().sum_all().unwrap();
    let g = y.backward().unwrap();
    let gx = g.get(x.as_tensor()).unwrap();
    assert_eq!(gx.dtype(), DType::F32);
    assert!(gx.is_contiguous());
    let got: Vec<f32> = gx.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(got, vec![1.0, 3.0, 1.0, 1.0, 3.0, 1.0]);
}
