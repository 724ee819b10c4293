# A downstream project, as a user writes it: only find_package and the exported target.
cmake_minimum_required(VERSION 3.21)
project(fcm_consumer LANGUAGES CXX)
find_package(fcm 0.1 CONFIG REQUIRED)
add_executable(consumer main.cpp)
target_link_libraries(consumer PRIVATE fcm::fcm)
