// The SDF decoder's activation, softplus with sharpness beta, and its first and second derivatives, as
// fused CPU loops that the compiler vectorises (float32). Built into the same extension as the hash
// grid (softnerf/model/hash_kernel.py); the autograd Functions around them are in
// softnerf/model/activations.py, which falls back to torch's softplus wherever these do not apply.
//
//   y    = softplus(x)  = max(x, 0) + log1p(exp(-|b x|)) / b
//   y'   = s            = sigmoid(b x)
//   y''  = b s (1 - s)
//
// exp is evaluated by Cody-Waite range reduction and a degree-6 polynomial, log1p(u) for u in [0, 1]
// as 2 atanh(u / (2 + u)) by its odd series: both within a few float32 ulps, with no library calls, so
// that one loop body is one vector body.

#include <torch/library.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty_like.h>

#include <cstdint>
#include <tuple>

namespace {

inline float exp_neg(float a) {  // exp(-a) for a >= 0 (flushes to ~1e-38 beyond a = 87)
  a = a < 87.0f ? a : 87.0f;
  const float x = -a;
  const float k = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;  // round(x / ln 2)
  float r = x - k * 0.693145751953125f;
  r = r - k * 1.428606765330187045e-06f;
  float p = 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(k) + 127) << 23;  // 2^k
  return p * __builtin_bit_cast(float, bits);
}

inline float log1p_unit(float u) {  // log1p(u) for u in [0, 1]
  const float s = u / (2.0f + u);
  const float z = s * s;
  float p = 1.0f / 13.0f;
  p = p * z + 1.0f / 11.0f;
  p = p * z + 1.0f / 9.0f;
  p = p * z + 1.0f / 7.0f;
  p = p * z + 1.0f / 5.0f;
  p = p * z + 1.0f / 3.0f;
  p = p * z + 1.0f;
  return 2.0f * s * p;
}

inline float sigmoid_of(float t) {  // sigmoid(t) from exp(-|t|), without overflow
  const float u = exp_neg(__builtin_fabsf(t));
  const float inv = 1.0f / (1.0f + u);
  return t >= 0.0f ? inv : u * inv;
}

constexpr int64_t kGrain = 4096;

void check(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), "softnerf_act: ", name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == at::kFloat, "softnerf_act: ", name, " must be float32");
  TORCH_CHECK(t.is_contiguous(), "softnerf_act: ", name, " must be contiguous");
}

at::Tensor softplus_forward(const at::Tensor& x, double beta) {
  check(x, "x");
  auto y = at::empty_like(x);
  const float* px = x.data_ptr<float>();
  float* py = y.data_ptr<float>();
  const float b = static_cast<float>(beta), ib = 1.0f / b;
  at::parallel_for(0, x.numel(), kGrain, [&](int64_t begin, int64_t end) {
#pragma omp simd
    for (int64_t i = begin; i < end; ++i) {
      const float v = px[i];
      py[i] = (v > 0.0f ? v : 0.0f) + log1p_unit(exp_neg(__builtin_fabsf(b * v))) * ib;
    }
  });
  return y;
}

// dL/dx = g * y'(x)
at::Tensor softplus_backward(const at::Tensor& grad, const at::Tensor& x, double beta) {
  check(x, "x");
  check(grad, "grad");
  TORCH_CHECK(grad.sizes() == x.sizes(), "softnerf_act: grad and x differ in shape");
  auto out = at::empty_like(x);
  const float* px = x.data_ptr<float>();
  const float* pg = grad.data_ptr<float>();
  float* po = out.data_ptr<float>();
  const float b = static_cast<float>(beta);
  at::parallel_for(0, x.numel(), kGrain, [&](int64_t begin, int64_t end) {
#pragma omp simd
    for (int64_t i = begin; i < end; ++i) po[i] = pg[i] * sigmoid_of(b * px[i]);
  });
  return out;
}

// The backward of (grad, x) -> grad * y'(x), given its output's gradient gg:
// (d/dgrad, d/dx) = (gg * y'(x), gg * grad * y''(x)).
std::tuple<at::Tensor, at::Tensor> softplus_double_backward(
    const at::Tensor& gg, const at::Tensor& grad, const at::Tensor& x, double beta) {
  check(x, "x");
  check(grad, "grad");
  check(gg, "gg");
  TORCH_CHECK(grad.sizes() == x.sizes() && gg.sizes() == x.sizes(),
              "softnerf_act: gg, grad and x differ in shape");
  auto d_grad = at::empty_like(x);
  auto d_x = at::empty_like(x);
  const float* px = x.data_ptr<float>();
  const float* pg = grad.data_ptr<float>();
  const float* pgg = gg.data_ptr<float>();
  float* pdg = d_grad.data_ptr<float>();
  float* pdx = d_x.data_ptr<float>();
  const float b = static_cast<float>(beta);
  at::parallel_for(0, x.numel(), kGrain, [&](int64_t begin, int64_t end) {
#pragma omp simd
    for (int64_t i = begin; i < end; ++i) {
      const float t = b * px[i];
      const float u = exp_neg(__builtin_fabsf(t));
      const float inv = 1.0f / (1.0f + u);
      pdg[i] = pgg[i] * (t >= 0.0f ? inv : u * inv);
      pdx[i] = pgg[i] * pg[i] * b * (u * inv * inv);  // s (1 - s) = u / (1 + u)^2, no cancellation
    }
  });
  return {d_grad, d_x};
}

}  // namespace

TORCH_LIBRARY(softnerf_act, m) {
  m.def("softplus_forward(Tensor x, float beta) -> Tensor");
  m.def("softplus_backward(Tensor grad, Tensor x, float beta) -> Tensor");
  m.def("softplus_double_backward(Tensor gg, Tensor grad, Tensor x, float beta) -> (Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(softnerf_act, CPU, m) {
  m.impl("softplus_forward", &softplus_forward);
  m.impl("softplus_backward", &softplus_backward);
  m.impl("softplus_double_backward", &softplus_double_backward);
}
