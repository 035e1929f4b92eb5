# Test insmos_header_layers (ctest and colcon test): the core's headers form layers, and no header
# includes one above it. Run as `cmake -DROOT=<repo> -P cmake/check_header_layers.cmake`.
#
# INSMOS_HEADER_LAYERS lists every header under include/insmos/ (except ros/), lowest first: a
# header may include only insmos headers listed before it. A header that is not listed fails the
# test too, so a new one is placed here on purpose. The conv engine (nn/, src/core/nn/) includes
# nothing of the method: only nn/ headers.
set(INSMOS_HEADER_LAYERS
  # the conv engine (target insmos_nn)
  nn/thread_pool.hpp nn/kernel_isa.hpp nn/sparse_tensor.hpp nn/sparse_conv.hpp nn/padded_conv.hpp
  nn/dense_conv.hpp
  # shared value types, file formats, small parts
  types.hpp box_filter.hpp intensity.hpp deskew.hpp kitti_io.hpp decision.hpp trace.hpp box_ops.hpp scan_window.hpp refinement.hpp
  # the exported model, the network's stages, the network, the entry point
  model.hpp motion_net.hpp motion_stream.hpp detector.hpp fusion.hpp network.hpp segmenter.hpp
  # adapters on top of the entry point (own targets)
  pcl/pcl_segmenter.hpp)

set(include_regex "^[ \t]*#[ \t]*include[ \t]*\"insmos/([^\"]+)\"")
set(bad "")
file(GLOB_RECURSE headers RELATIVE ${ROOT}/include/insmos ${ROOT}/include/insmos/*.hpp)
foreach(h ${headers})
  if(h MATCHES "^ros/")
    continue()
  endif()
  list(FIND INSMOS_HEADER_LAYERS ${h} rank)
  if(rank LESS 0)
    string(APPEND bad "\n  include/insmos/${h}: not in INSMOS_HEADER_LAYERS (cmake/check_header_layers.cmake)")
    continue()
  endif()
  file(STRINGS ${ROOT}/include/insmos/${h} lines REGEX "${include_regex}")
  foreach(line ${lines})
    string(REGEX REPLACE "${include_regex}.*" "\\1" used "${line}")
    list(FIND INSMOS_HEADER_LAYERS ${used} used_rank)
    if(NOT used_rank LESS rank)
      string(APPEND bad "\n  include/insmos/${h} includes insmos/${used}, which is not below it")
    endif()
  endforeach()
endforeach()

file(GLOB nn_sources ${ROOT}/src/core/nn/*.cpp ${ROOT}/src/core/nn/*.hpp ${ROOT}/include/insmos/nn/*.hpp)
foreach(f ${nn_sources})
  file(STRINGS ${f} lines REGEX "${include_regex}")
  foreach(line ${lines})
    string(REGEX REPLACE "${include_regex}.*" "\\1" used "${line}")
    if(NOT used MATCHES "^nn/")
      string(APPEND bad "\n  ${f} includes insmos/${used}: the conv engine includes only insmos/nn/ headers")
    endif()
  endforeach()
endforeach()

if(bad)
  message(FATAL_ERROR "header layering broken:${bad}")
endif()
list(LENGTH headers n)
message(STATUS "insmos headers are layered (${n} headers under ${ROOT}/include/insmos)")
