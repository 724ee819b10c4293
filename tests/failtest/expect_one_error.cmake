# Runs a compile that must fail (CMD, its arguments joined by "|") and checks that it fails with exactly one "error:" line,
# and that this line matches MESSAGE: the library's sentence, first failure only, with no cascade after it.
#   cmake -DCMD=... -DMESSAGE=... -P expect_one_error.cmake
string(REPLACE "|" ";" CMD "${CMD}")
execute_process(COMMAND ${CMD} RESULT_VARIABLE rc OUTPUT_VARIABLE out ERROR_VARIABLE err)
set(all "${out}${err}")
string(REPLACE ";" "," all "${all}")  # a message's own ';' would split the list of matches
if(rc EQUAL 0)
  message(FATAL_ERROR "the compile succeeded; it must fail")
endif()
string(REGEX MATCHALL "error:[^\n]*" errors "${all}")
list(LENGTH errors n)
if(NOT n EQUAL 1)
  message(FATAL_ERROR "expected exactly one error, got ${n}:\n${all}")
endif()
if(NOT all MATCHES "${MESSAGE}")
  message(FATAL_ERROR "the error does not carry the library's message '${MESSAGE}':\n${all}")
endif()
message(STATUS "one error, the library's: ${errors}")
