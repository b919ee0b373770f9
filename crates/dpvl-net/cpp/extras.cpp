// What dpvl needs of libtorch that tch does not bind:
//  - the autocast switches for one device type (tch binds them only for CUDA, and only with
//    CUDA's default dtype, fp16); they only set thread-local flags and never throw;
//  - leaky_relu_ (in place) with a slope other than 0.01 (tch binds only the default);
//    PVNet's decoder uses 0.1, and max(y, 0.1 y) in its place cost 7x the time, backward
//    included;
//  - Adam's fused kernel (torch.optim.Adam(fused=True)), one pass over each parameter instead
//    of a dozen tensor operations with their temporaries.
#include <ATen/autocast_mode.h>
#include <ATen/core/grad_mode.h>
#include <ATen/ops/_fused_adam.h>
#include <ATen/ops/full.h>
#include <ATen/ops/leaky_relu.h>

#include <cstring>
#include <exception>
#include <vector>

namespace {
c10::DeviceType device_of(int device) {
  return device == 1 ? c10::DeviceType::CUDA : c10::DeviceType::CPU;
}

// The exception's message into the caller's buffer of `len` bytes, NUL-terminated.
void copy_error(const std::exception& e, char* error, int len) {
  if (len > 0) {
    std::strncpy(error, e.what(), len - 1);
    error[len - 1] = 0;
  }
}
}  // namespace

extern "C" {

// Enables or disables autocast to bfloat16 on `device` (0: CPU, 1: CUDA) for this thread.
// Returns whether it was enabled before.
bool dpvl_autocast_set_bf16(int device, bool enabled) {
  const auto d = device_of(device);
  const bool before = at::autocast::is_autocast_enabled(d);
  if (enabled) {
    at::autocast::set_autocast_dtype(d, at::kBFloat16);
  }
  at::autocast::set_autocast_enabled(d, enabled);
  return before;
}

// Whether autocast is enabled on `device` for this thread.
bool dpvl_autocast_is_enabled(int device) {
  return at::autocast::is_autocast_enabled(device_of(device));
}

// The dtype autocast casts to on `device`, as libtorch's ScalarType number.
int dpvl_autocast_dtype(int device) {
  return static_cast<int>(at::autocast::get_autocast_dtype(device_of(device)));
}

// leaky_relu_(x, slope) in place; returns 0, or 1 with the exception's message in `error`.
int dpvl_leaky_relu_(at::Tensor* x, double slope, char* error, int error_len) {
  try {
    at::leaky_relu_(*x, slope);
    return 0;
  } catch (const std::exception& e) {
    copy_error(e, error, error_len);
    return 1;
  }
}

// One Adam step (PyTorch's ORIGINAL mode, no weight decay, no amsgrad) over `n` parameters
// with their gradients and moments, all of one dtype and layout per parameter. `step` is the
// update's 1-based number, for the bias corrections. Returns 0, or 1 with the exception's
// message in `error` (at most `error_len` bytes, NUL-terminated).
int dpvl_fused_adam(at::Tensor** params, at::Tensor** grads, at::Tensor** exp_avgs,
                    at::Tensor** exp_avg_sqs, int n, double step, double lr, double beta1,
                    double beta2, double eps, char* error, int error_len) {
  try {
    at::NoGradGuard no_grad;
    std::vector<at::Tensor> p, g, m, v, steps;
    for (int i = 0; i < n; ++i) {
      p.push_back(*params[i]);
      g.push_back(*grads[i]);
      m.push_back(*exp_avgs[i]);
      v.push_back(*exp_avg_sqs[i]);
    }
    const auto step_t = at::full({}, step, p.empty() ? at::TensorOptions(at::kFloat)
                                                     : p[0].options().dtype(at::kFloat));
    steps.assign(p.size(), step_t);
    at::_fused_adam_(p, g, m, v, {}, steps, lr, beta1, beta2, 0.0, eps, false, false);
    return 0;
  } catch (const std::exception& e) {
    copy_error(e, error, error_len);
    return 1;
  }
}

}  // extern "C"
