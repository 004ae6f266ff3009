# Build options of posematcher's compiled core.
#   POSEMATCHER_NATIVE   -march=native (default OFF: portable wheels; the in-place `make build` turns it ON)
#   POSEMATCHER_ISA_LEVELS  the instruction-set levels to build besides (or instead of) the default module, each as
#                        its own module posematcher/_core_<level>*.so: "baseline" (x86-64, SSE2), "avx2"
#                        (x86-64-v3: AVX2, FMA, BMI2, F16C) and "avx512" (x86-64-v4: AVX-512 F/BW/CD/DQ/VL).
#                        posematcher/ops/_core.py loads the best one this CPU runs (POSEMATCHER_ISA forces one).
#                        Wheels build all three and no -march=native module (pyproject.toml).
#   POSEMATCHER_DEFAULT_MODULE  build the module posematcher/_core*.so (native with POSEMATCHER_NATIVE, else
#                        baseline); default ON
#   POSEMATCHER_SANITIZE AddressSanitizer + UndefinedBehaviorSanitizer build (see README, "Sanitizers")
#   POSEMATCHER_INPLACE  write the modules into the source tree's posematcher/ (development builds)
option(POSEMATCHER_NATIVE "Compile with -march=native" OFF)
set(POSEMATCHER_ISA_LEVELS "" CACHE STRING "ISA levels to build as posematcher/_core_<level> modules (baseline;avx2;avx512)")
option(POSEMATCHER_DEFAULT_MODULE "Build posematcher/_core (native or baseline)" ON)
option(POSEMATCHER_SANITIZE "Build with -fsanitize=address,undefined" OFF)
option(POSEMATCHER_INPLACE "Place the built module in the source tree (posematcher/)" OFF)

# The compiler flags of each level (GCC/Clang names of the x86-64 micro-architecture levels).
set(POSEMATCHER_ISA_FLAGS_baseline "")
set(POSEMATCHER_ISA_FLAGS_avx2 "-march=x86-64-v3")
set(POSEMATCHER_ISA_FLAGS_avx512 "-march=x86-64-v4")

function(posematcher_apply_options target)
  target_compile_options(${target} PRIVATE -O3 -Wall -Wextra -Wno-unused-parameter)
  if(POSEMATCHER_SANITIZE)
    target_compile_options(${target} PRIVATE -fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined -g)
    target_link_options(${target} PRIVATE -fsanitize=address,undefined)
  endif()
endfunction()
