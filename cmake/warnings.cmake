# Project-wide warning set; third-party headers come in as SYSTEM so they stay quiet.
function(stwam_set_warnings target)
  target_compile_options(${target} PRIVATE -Wall -Wextra -Wno-unused-parameter)
endfunction()

# LibTorch headers cost ~20 s per translation unit; every torch-using target precompiles them.
function(stwam_torch_pch target)
  target_precompile_headers(${target} PRIVATE <torch/torch.h> <string> <vector> <map> <memory>)
endfunction()
