# insmos: LiDAR moving-object segmentation (InsMOS) for ROS 1, with a ROS-free C++17 core.
#
# Two modes (docs/BUILDING.md):
#   * ROS (catkin found, INSMOS_CORE_ONLY=OFF): messages, insmos_nn, insmos_core, insmos_pcl (where
#     PCL is found), the nodelet and node, tools, the gtest binaries; built by scripts/build.sh
#     with colcon.
#   * Core only (no catkin, or -DINSMOS_CORE_ONLY=ON): insmos_nn, insmos_core, insmos_pcl (where
#     PCL is found), tools and their gtest binaries with plain CMake:
#       cmake -S . -B build-core && cmake --build build-core && ctest --test-dir build-core
#
# Sources are globbed (CONFIGURE_DEPENDS), so adding a file needs no edit here:
#   src/core/nn/*.cpp    -> library insmos_nn, the conv engine (sparse tensor, coordinate sets,
#                           kernel maps, sparse/dense/padded convolutions, micro-kernels, thread
#                           pool; headers include/insmos/nn/; Eigen, Threads)
#   src/core/nn/tools/*.cpp -> one executable per file linking insmos_nn only (bench_kernels)
#   src/core/*.cpp       -> library insmos_core, the method (ROS-free: insmos_nn, nlohmann_json)
#   src/tools/*.cpp      -> one ROS-free executable per file, named after the file
#   src/pcl/*.cpp        -> library insmos_pcl, the PCL adapter (include/insmos/pcl/), where
#                           find_package(PCL COMPONENTS common) succeeds; test/pcl/*.cpp -> its gtests
#   test/nn/*.cpp        -> gtest binary insmos_nn_tests (links insmos_nn only)
#   test/core/*.cpp      -> one gtest binary insmos_core_tests (main() is in test/core/test_main.cpp,
#                           which insmos_nn_tests shares)
#   src/ros/*.cpp        -> shared library insmos_nodelet (the nodelet plugin)     [ROS mode only]
#   src/ros/node/*.cpp   -> executable insmos_node                                 [ROS mode only]
#   msg/*.msg            -> insmos/<Name> messages                                 [ROS mode only]
#   cfg/*.cfg            -> dynamic_reconfigure headers                            [ROS mode only]
cmake_minimum_required(VERSION 3.16)
project(insmos VERSION 0.1.0 LANGUAGES CXX)

option(INSMOS_CORE_ONLY "Build only the ROS-free core, tools and tests, even where catkin is found" OFF)
option(INSMOS_NATIVE "Compile everything with -march=native (binaries then need this CPU)" OFF)
option(INSMOS_OPENMP "Link insmos_core with OpenMP and define INSMOS_HAVE_OPENMP" OFF)
option(INSMOS_BUILD_TESTS "Core-only mode: build insmos_core_tests (ROS mode follows CATKIN_ENABLE_TESTING)" ON)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type (Release, RelWithDebInfo, Debug)" FORCE)
endif()
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
# insmos_core is static and linked into the nodelet's shared library.
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

# Applied to every target: Eigen objects shared between translation units built with different
# -march settings can disagree on alignment and vectorisation.
set(INSMOS_WARNINGS -Wall -Wextra)
if(INSMOS_NATIVE)
  add_compile_options(-march=native)
  # GCC 12 reports false "may be used uninitialized" inside avx512fintrin.h for Eigen's
  # reductions on AVX-512 machines (dozens per file); portable builds keep the warning.
  if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
    list(APPEND INSMOS_WARNINGS -Wno-maybe-uninitialized)
  endif()
endif()

find_package(Eigen3 REQUIRED NO_MODULE)
find_package(nlohmann_json 3.2 REQUIRED)
find_package(Threads REQUIRED)
if(INSMOS_OPENMP)
  find_package(OpenMP REQUIRED COMPONENTS CXX)
endif()

# The optional PCL adapter (libpcl-dev); the core never needs PCL.
find_package(PCL 1.10 QUIET COMPONENTS common)
message(STATUS "insmos: PCL found (the adapter insmos_pcl is built): ${PCL_FOUND}")

# ---------------------------------------------------------------- mode
set(INSMOS_ROS OFF)
if(NOT INSMOS_CORE_ONLY)
  find_package(catkin QUIET)
  if(catkin_FOUND)
    set(INSMOS_ROS ON)
  else()
    message(STATUS "insmos: catkin not found, building the ROS-free core only")
  endif()
endif()
message(STATUS "insmos: mode ${CMAKE_BUILD_TYPE}, ROS=${INSMOS_ROS}, NATIVE=${INSMOS_NATIVE}, OPENMP=${INSMOS_OPENMP}")

set(INSMOS_SRC ${CMAKE_CURRENT_SOURCE_DIR}/src)
file(GLOB INSMOS_NN_SOURCES CONFIGURE_DEPENDS ${INSMOS_SRC}/core/nn/*.cpp)
file(GLOB INSMOS_NN_TOOL_SOURCES CONFIGURE_DEPENDS ${INSMOS_SRC}/core/nn/tools/*.cpp)
file(GLOB INSMOS_CORE_SOURCES CONFIGURE_DEPENDS ${INSMOS_SRC}/core/*.cpp)
file(GLOB INSMOS_TOOL_SOURCES CONFIGURE_DEPENDS ${INSMOS_SRC}/tools/*.cpp)
file(GLOB INSMOS_NN_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test/nn/*.cpp)
file(GLOB INSMOS_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test/core/*.cpp)
file(GLOB INSMOS_PCL_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test/pcl/*.cpp)
set(INSMOS_TEST_MAIN ${CMAKE_CURRENT_SOURCE_DIR}/test/core/test_main.cpp)

if(INSMOS_ROS)
  # Every ROS dependency is required once catkin is there: a half-built ROS package is worse
  # than a clear configure error (use -DINSMOS_CORE_ONLY=ON to build without ROS).
  set(INSMOS_CATKIN_COMPONENTS
    roscpp roslib nodelet pluginlib tf2 tf2_ros tf2_eigen tf2_sensor_msgs sensor_msgs geometry_msgs
    std_msgs visualization_msgs diagnostic_updater dynamic_reconfigure message_filters
    message_generation)
  find_package(catkin REQUIRED COMPONENTS ${INSMOS_CATKIN_COMPONENTS})

  # jsk_recognition_msgs is optional (not packaged by Debian): with it the nodelet publishes
  # jsk_recognition_msgs/BoundingBoxArray instead of insmos/BoundingBoxArray (same md5sum).
  find_package(jsk_recognition_msgs QUIET NO_MODULE)
  message(STATUS "insmos: jsk_recognition_msgs found: ${jsk_recognition_msgs_FOUND}")

  add_message_files(DIRECTORY msg)
  generate_messages(DEPENDENCIES std_msgs geometry_msgs sensor_msgs)

  file(GLOB INSMOS_CFG_FILES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cfg/*.cfg)
  if(INSMOS_CFG_FILES)
    generate_dynamic_reconfigure_options(${INSMOS_CFG_FILES})
    # cfg/InsMOS.cfg reads the core's table of refinement parameters: regenerate when it changes.
    add_custom_command(OUTPUT ${CATKIN_DEVEL_PREFIX}/${CATKIN_PACKAGE_INCLUDE_DESTINATION}/InsMOSConfig.h
      DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/include/insmos/refinement_parameters.def APPEND)
  endif()

  file(GLOB INSMOS_ROS_SOURCES CONFIGURE_DEPENDS ${INSMOS_SRC}/ros/*.cpp)
  file(GLOB INSMOS_NODE_SOURCES CONFIGURE_DEPENDS ${INSMOS_SRC}/ros/node/*.cpp)
  set(INSMOS_EXPORTED_LIBRARIES insmos_nodelet insmos_core insmos_nn)
  set(INSMOS_EXPORTED_DEPENDS "")
  if(PCL_FOUND)
    list(APPEND INSMOS_EXPORTED_LIBRARIES insmos_pcl)
    list(APPEND INSMOS_EXPORTED_DEPENDS PCL)
  endif()

  catkin_package(
    INCLUDE_DIRS include
    LIBRARIES ${INSMOS_EXPORTED_LIBRARIES}
    CATKIN_DEPENDS message_runtime std_msgs geometry_msgs sensor_msgs
    DEPENDS ${INSMOS_EXPORTED_DEPENDS}
  )
endif()

# ---------------------------------------------------------------- the conv engine
add_library(insmos_nn STATIC ${INSMOS_NN_SOURCES})
target_include_directories(insmos_nn PUBLIC
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include>
  $<INSTALL_INTERFACE:include>)
target_link_libraries(insmos_nn PUBLIC Eigen3::Eigen Threads::Threads)
target_compile_options(insmos_nn PRIVATE ${INSMOS_WARNINGS})
if(INSMOS_OPENMP)
  target_link_libraries(insmos_nn PUBLIC OpenMP::OpenMP_CXX)
  target_compile_definitions(insmos_nn PUBLIC INSMOS_HAVE_OPENMP=1)
endif()

# ---------------------------------------------------------------- the ROS-free core (the method)
add_library(insmos_core STATIC ${INSMOS_CORE_SOURCES})
# The decision rule must round like PyTorch's separate float32 multiply and add (no FMA).
set_source_files_properties(${INSMOS_SRC}/core/decision.cpp PROPERTIES COMPILE_OPTIONS -ffp-contract=off)
# Odometry-frame cells must round like numpy's separate float64 multiplies and adds (no FMA).
set_source_files_properties(${INSMOS_SRC}/core/odometry_cells.cpp PROPERTIES COMPILE_OPTIONS -ffp-contract=off)
target_include_directories(insmos_core PUBLIC
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include>
  $<INSTALL_INTERFACE:include>)
target_link_libraries(insmos_core PUBLIC insmos_nn Eigen3::Eigen nlohmann_json::nlohmann_json Threads::Threads)
target_compile_options(insmos_core PRIVATE ${INSMOS_WARNINGS})

# ---------------------------------------------------------------- the PCL adapter
set(INSMOS_PCL_TARGETS "")
if(PCL_FOUND)
  add_library(insmos_pcl STATIC ${INSMOS_SRC}/pcl/pcl_segmenter.cpp)
  target_include_directories(insmos_pcl SYSTEM PUBLIC ${PCL_INCLUDE_DIRS})
  target_link_libraries(insmos_pcl PUBLIC insmos_core ${PCL_LIBRARIES})
  target_compile_definitions(insmos_pcl PUBLIC ${PCL_DEFINITIONS})
  target_compile_options(insmos_pcl PRIVATE ${INSMOS_WARNINGS})
  set(INSMOS_PCL_TARGETS insmos_pcl)
endif()

set(INSMOS_TOOL_TARGETS "")
# source, then the library it links: one executable named after the file.
function(insmos_add_tool source library)
  get_filename_component(name ${source} NAME_WE)
  add_executable(${name} ${source})
  target_link_libraries(${name} PRIVATE ${library})
  target_compile_options(${name} PRIVATE ${INSMOS_WARNINGS})
  set(INSMOS_TOOL_TARGETS ${INSMOS_TOOL_TARGETS} ${name} PARENT_SCOPE)
endfunction()
foreach(source ${INSMOS_NN_TOOL_SOURCES})
  insmos_add_tool(${source} insmos_nn)
endforeach()
foreach(source ${INSMOS_TOOL_SOURCES})
  insmos_add_tool(${source} insmos_core)
endforeach()

# ---------------------------------------------------------------- the ROS wrapper
if(INSMOS_ROS)
  # Generated message (and dynamic_reconfigure) headers live in the devel space.
  set(INSMOS_ROS_INCLUDE_DIRS
    ${CMAKE_CURRENT_SOURCE_DIR}/src/ros
    ${CATKIN_DEVEL_PREFIX}/${CATKIN_GLOBAL_INCLUDE_DESTINATION}
    ${catkin_INCLUDE_DIRS})
  set(INSMOS_ROS_LIBRARIES ${catkin_LIBRARIES})
  if(TARGET pluginlib::pluginlib)
    list(APPEND INSMOS_ROS_LIBRARIES pluginlib::pluginlib)
  endif()
  set(INSMOS_ROS_DEFINITIONS "")
  if(jsk_recognition_msgs_FOUND)
    list(APPEND INSMOS_ROS_INCLUDE_DIRS ${jsk_recognition_msgs_INCLUDE_DIRS})
    list(APPEND INSMOS_ROS_DEFINITIONS INSMOS_HAVE_JSK_MSGS=1)
  endif()

  # target, then PUBLIC or PRIVATE: ROS includes, libraries, generated headers first.
  function(insmos_ros_target target scope)
    target_include_directories(${target} ${scope} ${INSMOS_ROS_INCLUDE_DIRS})
    target_link_libraries(${target} ${scope} insmos_core ${INSMOS_ROS_LIBRARIES})
    target_compile_definitions(${target} ${scope} ${INSMOS_ROS_DEFINITIONS})
    target_compile_options(${target} PRIVATE ${INSMOS_WARNINGS})
    add_dependencies(${target} ${${PROJECT_NAME}_EXPORTED_TARGETS} ${catkin_EXPORTED_TARGETS}
      ${jsk_recognition_msgs_EXPORTED_TARGETS})
  endfunction()

  add_library(insmos_nodelet SHARED ${INSMOS_ROS_SOURCES})
  insmos_ros_target(insmos_nodelet PUBLIC)
  add_executable(insmos_node ${INSMOS_NODE_SOURCES})
  insmos_ros_target(insmos_node PRIVATE)
  target_link_libraries(insmos_node PRIVATE insmos_nodelet)
  set(INSMOS_ROS_TARGETS insmos_nodelet insmos_node)
  message(STATUS "insmos: ROS targets: ${INSMOS_ROS_TARGETS}")
endif()

# ---------------------------------------------------------------- tests
set(INSMOS_SHARED_DATA_DIR ${CMAKE_CURRENT_SOURCE_DIR}/../shared/data)
get_filename_component(INSMOS_SHARED_DATA_DIR ${INSMOS_SHARED_DATA_DIR} ABSOLUTE)

# target, then the library it tests (insmos_core, insmos_nn, insmos_pcl).
function(insmos_configure_tests target library)
  target_link_libraries(${target} ${library} Threads::Threads)
  target_compile_options(${target} PRIVATE ${INSMOS_WARNINGS})
  # Real data (../shared/data) is used when present; the env var INSMOS_SHARED_DATA overrides.
  target_compile_definitions(${target} PRIVATE INSMOS_SHARED_DATA_DIR="${INSMOS_SHARED_DATA_DIR}"
    INSMOS_SOURCE_DIR="${CMAKE_CURRENT_SOURCE_DIR}")
endfunction()

# target, library, sources...: one gtest binary, catkin's in ROS mode, else plain CMake with one
# ctest entry per test (gtest_discover_tests).
function(insmos_add_gtest target library)
  if(INSMOS_ROS)
    catkin_add_gtest(${target} ${ARGN})
    if(TARGET ${target})
      insmos_configure_tests(${target} ${library})
    endif()
  else()
    add_executable(${target} ${ARGN})
    target_link_libraries(${target} GTest::gtest)
    insmos_configure_tests(${target} ${library})
    gtest_discover_tests(${target}
      DISCOVERY_MODE PRE_TEST
      PROPERTIES SKIP_REGULAR_EXPRESSION "\\[  SKIPPED \\]")
  endif()
endfunction()

# The core must never include a ROS header. Debian installs ROS headers in /usr/include, so the
# compiler would not notice: a test scans include/insmos and src/core.
set(INSMOS_ROS_FREE_CHECK ${CMAKE_CURRENT_BINARY_DIR}/insmos_check_ros_free.cmake)
file(WRITE ${INSMOS_ROS_FREE_CHECK} [=[
file(GLOB_RECURSE files ${ROOT}/include/insmos/* ${ROOT}/src/core/*)
set(pattern "^[ \t]*#[ \t]*include[ \t]*[<\"](ros|nodelet|pluginlib|tf|tf2|tf2_ros|tf2_eigen|tf2_sensor_msgs|tf2_geometry_msgs|sensor_msgs|geometry_msgs|std_msgs|visualization_msgs|diagnostic_msgs|diagnostic_updater|dynamic_reconfigure|message_filters|pcl_conversions|pcl_ros|rosbag|jsk_recognition_msgs|insmos/BoundingBox|insmos/BoundingBoxArray)[/.]")
set(bad "")
foreach(f ${files})
  file(STRINGS ${f} hits REGEX "${pattern}")
  foreach(h ${hits})
    string(APPEND bad "\n  ${f}: ${h}")
  endforeach()
endforeach()
if(bad)
  message(FATAL_ERROR "the ROS-free core includes ROS headers:${bad}")
endif()
message(STATUS "insmos core is ROS-free (${ROOT})")
]=])

# No core header includes one above it (the layers are listed in the script).
set(INSMOS_HEADER_LAYERS_CHECK ${CMAKE_CURRENT_SOURCE_DIR}/cmake/check_header_layers.cmake)

if(INSMOS_ROS)
  if(CATKIN_ENABLE_TESTING)
    insmos_add_gtest(insmos_core_tests insmos_core ${INSMOS_TEST_SOURCES})
    insmos_add_gtest(insmos_nn_tests insmos_nn ${INSMOS_NN_TEST_SOURCES} ${INSMOS_TEST_MAIN})
    if(PCL_FOUND)
      insmos_add_gtest(insmos_pcl_tests insmos_pcl ${INSMOS_PCL_TEST_SOURCES} ${INSMOS_TEST_MAIN})
    endif()
  endif()
  # ROS-layer gtests (conversions, parameters): ROS message types, no master. They compile the
  # src/ros sources they test instead of linking the nodelet library, which needs the whole core.
  file(GLOB INSMOS_ROS_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test/ros/*.cpp)
  if(CATKIN_ENABLE_TESTING AND INSMOS_ROS_TEST_SOURCES)
    set(INSMOS_ROS_TESTED_SOURCES ${INSMOS_ROS_SOURCES})
    list(FILTER INSMOS_ROS_TESTED_SOURCES EXCLUDE REGEX "_nodelet\\.cpp$")
    catkin_add_gtest(insmos_ros_tests ${INSMOS_ROS_TEST_SOURCES} ${INSMOS_ROS_TESTED_SOURCES})
    if(TARGET insmos_ros_tests)
      # catkin_add_gtest uses the plain target_link_libraries signature, so no insmos_ros_target.
      target_include_directories(insmos_ros_tests PRIVATE ${INSMOS_ROS_INCLUDE_DIRS})
      # INSMOS_SOURCE_DIR: the marker test reads config/insmos.rviz's default view
      target_compile_definitions(insmos_ros_tests PRIVATE ${INSMOS_ROS_DEFINITIONS}
        INSMOS_SOURCE_DIR="${CMAKE_CURRENT_SOURCE_DIR}")
      target_compile_options(insmos_ros_tests PRIVATE ${INSMOS_WARNINGS})
      target_link_libraries(insmos_ros_tests insmos_core ${INSMOS_ROS_LIBRARIES})
      add_dependencies(insmos_ros_tests ${${PROJECT_NAME}_EXPORTED_TARGETS} ${catkin_EXPORTED_TARGETS})
    endif()
  endif()
  if(CATKIN_ENABLE_TESTING)
    add_test(NAME insmos_core_is_ros_free
      COMMAND ${CMAKE_COMMAND} -DROOT=${CMAKE_CURRENT_SOURCE_DIR} -P ${INSMOS_ROS_FREE_CHECK})
    add_test(NAME insmos_header_layers
      COMMAND ${CMAKE_COMMAND} -DROOT=${CMAKE_CURRENT_SOURCE_DIR} -P ${INSMOS_HEADER_LAYERS_CHECK})
  endif()
elseif(INSMOS_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  include(GoogleTest)
  insmos_add_gtest(insmos_core_tests insmos_core ${INSMOS_TEST_SOURCES})
  insmos_add_gtest(insmos_nn_tests insmos_nn ${INSMOS_NN_TEST_SOURCES} ${INSMOS_TEST_MAIN})
  if(PCL_FOUND)
    insmos_add_gtest(insmos_pcl_tests insmos_pcl ${INSMOS_PCL_TEST_SOURCES} ${INSMOS_TEST_MAIN})
  endif()
  # Same target name as catkin's, so `cmake --build <dir> --target tests` works in both modes.
  set(INSMOS_TEST_TARGETS "")
  foreach(target insmos_core_tests insmos_nn_tests insmos_pcl_tests)
    if(TARGET ${target})
      list(APPEND INSMOS_TEST_TARGETS ${target})
    endif()
  endforeach()
  if(INSMOS_TEST_TARGETS)
    add_custom_target(tests DEPENDS ${INSMOS_TEST_TARGETS})
  endif()
  add_test(NAME insmos_core_is_ros_free
    COMMAND ${CMAKE_COMMAND} -DROOT=${CMAKE_CURRENT_SOURCE_DIR} -P ${INSMOS_ROS_FREE_CHECK})
  add_test(NAME insmos_header_layers
    COMMAND ${CMAKE_COMMAND} -DROOT=${CMAKE_CURRENT_SOURCE_DIR} -P ${INSMOS_HEADER_LAYERS_CHECK})
endif()

# ---------------------------------------------------------------- install
if(INSMOS_ROS)
  install(TARGETS insmos_nn insmos_core ${INSMOS_PCL_TARGETS} ${INSMOS_ROS_TARGETS} ${INSMOS_TOOL_TARGETS}
    ARCHIVE DESTINATION ${CATKIN_PACKAGE_LIB_DESTINATION}
    LIBRARY DESTINATION ${CATKIN_PACKAGE_LIB_DESTINATION}
    RUNTIME DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  install(DIRECTORY include/insmos/ DESTINATION ${CATKIN_PACKAGE_INCLUDE_DESTINATION})
  install(FILES nodelet_plugins.xml DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})
  foreach(dir launch config models scripts)
    if(IS_DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR}/${dir})
      install(DIRECTORY ${dir}/ DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION}/${dir}
        USE_SOURCE_PERMISSIONS)
    endif()
  endforeach()
else()
  include(GNUInstallDirs)
  install(TARGETS insmos_nn insmos_core ${INSMOS_PCL_TARGETS} ${INSMOS_TOOL_TARGETS}
    ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
    LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}
    RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
  install(DIRECTORY include/insmos/ DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/insmos)
endif()
