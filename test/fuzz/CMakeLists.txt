# libFuzzer targets (scripts/fuzz.sh builds and runs them; docs/ROS.md "Failure behaviour").
# A project of its own, built with clang into build-fuzz/ with
# -fsanitize=fuzzer,address,undefined; the core and the tested src/ros sources are compiled in
# with the same instrumentation. ROS headers and libraries come from Debian's /usr.
#
#   fuzz_cloud_conversion   sensor_msgs/PointCloud2 -> points and point times, de-skew
#                           (src/ros/cloud_conversion.cpp, point_times.cpp, src/core/deskew.cpp)
#   fuzz_model_loader       model .json + .safetensors (src/core/model.cpp)
#   fuzz_params             the private parameters (src/ros/params.cpp)
cmake_minimum_required(VERSION 3.16)
project(insmos_fuzz LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "the fuzz targets need clang (libFuzzer): CXX=clang++")
endif()

get_filename_component(ROOT ${CMAKE_CURRENT_SOURCE_DIR}/../.. ABSOLUTE)
find_package(Eigen3 REQUIRED NO_MODULE)
find_package(nlohmann_json 3.2 REQUIRED)
find_package(Threads REQUIRED)
find_library(ROSTIME rostime REQUIRED)
find_library(CPP_COMMON cpp_common REQUIRED)
find_library(XMLRPCPP xmlrpcpp REQUIRED)
find_path(XMLRPCPP_INCLUDE xmlrpcpp/XmlRpcValue.h REQUIRED)

# -fno-sanitize-recover: any UB finding stops the run, like a crash.
set(SANITIZE -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer -g -O1)
add_compile_options(${SANITIZE})
add_link_options(-fsanitize=address,undefined)

# Recursive: the core may grow subfolders (src/core/nn/).
file(GLOB_RECURSE CORE_SOURCES CONFIGURE_DEPENDS ${ROOT}/src/core/*.cpp)
add_library(insmos_core_fuzz STATIC ${CORE_SOURCES})
target_compile_options(insmos_core_fuzz PRIVATE -fsanitize=fuzzer-no-link)
target_include_directories(insmos_core_fuzz PUBLIC ${ROOT}/include)
target_link_libraries(insmos_core_fuzz PUBLIC Eigen3::Eigen nlohmann_json::nlohmann_json Threads::Threads)

function(insmos_fuzz_target name)
  add_executable(${name} ${name}.cpp ${ARGN})
  target_compile_options(${name} PRIVATE -fsanitize=fuzzer)
  target_link_options(${name} PRIVATE -fsanitize=fuzzer)
  target_include_directories(${name} PRIVATE ${ROOT}/src/ros ${XMLRPCPP_INCLUDE} ${XMLRPCPP_INCLUDE}/xmlrpcpp)
  target_link_libraries(${name} PRIVATE insmos_core_fuzz ${ROSTIME} ${CPP_COMMON} ${XMLRPCPP})
endfunction()

insmos_fuzz_target(fuzz_cloud_conversion ${ROOT}/src/ros/cloud_conversion.cpp ${ROOT}/src/ros/point_times.cpp)
insmos_fuzz_target(fuzz_model_loader)
insmos_fuzz_target(fuzz_params ${ROOT}/src/ros/params.cpp)
