#include "model/mot/kv_cache.h"

namespace stwam {

void StaticPrefixCache::Append(torch::Tensor k, torch::Tensor v) {
  k_.push_back(std::move(k));
  v_.push_back(std::move(v));
}

int64_t StaticPrefixCache::bytes() const {
  int64_t total = 0;
  for (size_t i = 0; i < k_.size(); ++i) total += k_[i].nbytes() + v_[i].nbytes();
  return total;
}

}  // namespace stwam
